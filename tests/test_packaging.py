"""The wheel's package list in pyproject.toml covers the source tree, and the MJCF is found."""

from __future__ import annotations

from pathlib import Path

import pytest

from faultquad.envs import robot

ROOT = Path(__file__).resolve().parents[1]


def _setuptools_table() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_is_listed():
    """A new sub-package missing from ``packages`` would be left out of a non-editable install."""
    inits = (ROOT / "faultquad").rglob("__init__.py")
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for p in inits}
    listed = set(_setuptools_table()["packages"])
    assert on_disk | {"faultquad.mjcf"} == listed


def test_mjcf_is_mapped_and_found():
    table = _setuptools_table()
    assert table["package-dir"]["faultquad.mjcf"] == "mjcf"
    assert "*.xml" in table["package-data"]["faultquad.mjcf"]
    for name in ("scene.xml", "lite3.xml"):
        assert Path(robot.mjcf_path(name)) == ROOT / "mjcf" / name
    with pytest.raises(FileNotFoundError, match="nope.xml"):
        robot.mjcf_path("nope.xml")


def test_public_api_resolves_and_import_stays_light():
    """``import faultquad`` imports no jax (the numpy-only runtime relies on it); every public
    name resolves to the object of the module the table names."""
    import subprocess
    import sys

    code = "import sys, faultquad; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.stdout.strip() == "False", out.stderr
    import importlib

    import faultquad

    for name, (module, attr) in faultquad._PUBLIC.items():
        assert getattr(faultquad, name) is getattr(importlib.import_module(module), attr)
    assert set(faultquad.__all__) == {"__version__", *faultquad._PUBLIC}
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = faultquad.nope
