"""The whole stack: `hpr up` (supervised processes), deployment (systemd), whole-stack experiments."""
