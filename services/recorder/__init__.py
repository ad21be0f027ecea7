"""Recorder, replay and reports: every bus message to MCAP, replay at any pace, thesis-style plots.

- ``mcapfile``: the MCAP layout (channels per key, JSON Schema, Foxglove channels), truncation-proof
  reading and ``recover``;
- ``recorder``: Zenoh callback → queue → writer thread; ``service``: ``hpr run recorder`` / ``hpr record``;
- ``replay``: ``hpr replay``; ``report``: ``hpr report``; ``cli``: the subcommands.
"""
