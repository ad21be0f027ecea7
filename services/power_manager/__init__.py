"""power_manager service package."""
