"""Run directories and exports written by an older faultquad (``tests/fixtures/runs_v0_1_0``:
the ``src/faultquad`` layout, before the move to ``faultquad/``) still load, and a run and its
export give the same weights."""

from __future__ import annotations

import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from faultquad.eval.sources import load_source

FIXTURES = Path(__file__).parent / "fixtures" / "runs_v0_1_0"


@pytest.fixture(scope="module")
def stored(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy (loading must never need to write into the repository's fixture)."""
    out = tmp_path_factory.mktemp("stored") / "runs"
    shutil.copytree(FIXTURES, out)
    return out


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_pearl_run_and_its_export_load_with_the_same_weights(stored: Path):
    run = load_source(str(stored / "ref_metarl"))
    exp = load_source(str(stored / "export_ref_metarl"))
    assert (run.kind, exp.kind) == ("run", "export")
    assert run.info["checkpoint_iteration"] == 2 and run.latent_size == 2
    assert run.env_config == exp.env_config
    for a, b in ((run.params.actor, exp.params.actor), (run.params.encoder, exp.params.encoder)):
        la, lb = _leaves(a), _leaves(b)
        assert len(la) == len(lb) > 0
        for x, y in zip(sorted(la, key=np.shape), sorted(lb, key=np.shape), strict=True):
            np.testing.assert_array_equal(x.reshape(y.shape), y)
    np.testing.assert_array_equal(run.params.obs_scale, exp.params.obs_scale)


def test_grbal_run_and_its_export_load_with_the_same_model(stored: Path):
    run = load_source(str(stored / "grbal"))
    exp = load_source(str(stored / "export_grbal"))
    assert (run.kind, exp.kind) == ("mb", "mb_export")
    assert run.name == exp.name == "grbal"
    assert run.agent.env == exp.agent.env
    la, lb = _leaves(run.params), _leaves(exp.params)
    assert len(la) == len(lb) > 0
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(x, y)
