"""Service packages; each with a ``service.py`` (``SERVICE``) is runnable as ``hpr run <name>``."""
