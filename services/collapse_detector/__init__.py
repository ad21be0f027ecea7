"""collapse_detector service package."""
