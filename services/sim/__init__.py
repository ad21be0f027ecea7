"""The simulator: the robot's hardware as plain Python models plus the `sim` service.

See docs/sim.md. Models (motor, battery, power, body, sensors, faults, plant) import no Zenoh.
"""
