"""psr_jax."""
