"""Helpers shared by every layer (no jax, no numpy)."""
