"""openpi_bridge."""
