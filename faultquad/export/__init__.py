"""Portable exports (``export``) and their numpy-only inference (``inference``).

No imports here, so that :mod:`faultquad.export.inference` stays free of jax.
``python -m faultquad.export`` runs :func:`faultquad.export.export.main`.
"""
