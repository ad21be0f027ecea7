"""io_bridge service package."""
