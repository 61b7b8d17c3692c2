"""psr_jax/data."""
