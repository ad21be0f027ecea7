"""recorder service package."""
