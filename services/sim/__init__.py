"""sim service package."""
