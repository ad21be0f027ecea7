"""The fleet: a robot's gateway to the ground station, the ground station, a fleet on one host (docs/fleet.md)."""
