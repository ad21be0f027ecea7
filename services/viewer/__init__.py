"""Live Foxglove view of the bus (docs/viewer.md)."""
