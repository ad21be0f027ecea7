"""Deterministic experiments on the closed loop (``hpr experiment controllers | kf | lifetime``) and the
simulator's load calibration, all run by the one harness in :mod:`experiments.harness`."""
