"""hepn-jax."""
