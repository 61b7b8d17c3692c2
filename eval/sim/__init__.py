"""eval/sim."""
