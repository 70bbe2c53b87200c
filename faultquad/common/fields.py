"""Dataclass field metadata keys shared by the configs of every layer (no jax, no numpy)."""

# Field metadata key: the value that configs stored before the field existed (or before its
# default changed) implicitly had; `config_from_dict(..., stored=True)` fills it in for them.
STORED_DEFAULT = "stored_default"
