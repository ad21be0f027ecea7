"""gps service package."""
