"""motion service package."""
