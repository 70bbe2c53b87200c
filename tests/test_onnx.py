"""ONNX export (``--format onnx``, ``export.export_onnx``): the graphs against numpy inference and
the trained flax actor, the manifest's ``onnx`` entry, the CLI and its errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import pytest
from tiny_exports import tiny_policy_export, tiny_sac_export

from faultquad.export import export, inference

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

OBS, ACT = 37, 12
ATOL = 1e-5


@pytest.fixture(scope="module")
def meta(tmp_path_factory: pytest.TempPathFactory) -> types.SimpleNamespace:
    """A tiny ref_metarl export (with an encoder), converted to ONNX in place."""
    d, nets, actor, encoder = tiny_policy_export(tmp_path_factory.mktemp("onnx") / "meta")
    export.export_onnx(d)
    return types.SimpleNamespace(dir=d, nets=nets, actor=actor, encoder=encoder)


@pytest.fixture(scope="module")
def sac(tmp_path_factory: pytest.TempPathFactory) -> types.SimpleNamespace:
    """A tiny latent-0 export, converted to ONNX into a new export directory."""
    root = tmp_path_factory.mktemp("onnx_sac")
    d, *_ = tiny_sac_export(root / "npz")
    return types.SimpleNamespace(dir=export.export_onnx(d, root / "onnx"))


def _session(path: Path) -> Any:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _manifest(d: Path) -> dict[str, Any]:
    return json.loads((d / "manifest.json").read_text())


def _edited(src: Path, out: Path, edit: Callable[[dict[str, Any]], Any]) -> Path:
    """A copy of export ``src`` at ``out`` with ``edit`` applied to its manifest, converted to
    ONNX again in place."""
    d = Path(shutil.copytree(src, out))
    m = _manifest(d)
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))
    return export.export_onnx(d)


def _actor_feeds(pol: inference.Policy, batch: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    feeds = {"obs": rng.normal(0.0, 1.0, (batch, OBS)).astype(np.float32)}
    if pol.latent_size:
        feeds["z"] = rng.normal(0.0, 1.0, (batch, pol.latent_size)).astype(np.float32)
    return feeds


def _check_actor(d: Path, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Assert actor.onnx of export ``d`` matches numpy inference on random raw observations
    (log_std: the numpy actor's, clipped to the bounds the manifest records); returns the
    ONNX outputs and feeds."""
    pol = inference.Policy.load(d)
    feeds = _actor_feeds(pol, batch, seed)
    action, mean, log_std = _session(d / "actor.onnx").run(["action", "mean", "log_std"], feeds)
    ref_mean, ref_log_std = pol.mean_log_std(feeds["obs"], feeds.get("z"))
    entry = _manifest(d)["onnx"]["actor"]
    assert action.shape == mean.shape == log_std.shape == (batch, ACT)
    assert action.dtype == np.float32
    assert 0.05 < np.abs(action).mean() < 0.95  # neither ~0 nor saturated: a real check
    np.testing.assert_allclose(action, pol.act(feeds["obs"], feeds.get("z")), rtol=0, atol=ATOL)
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=ATOL)
    clipped = np.clip(ref_log_std, entry["log_std_min"], entry["log_std_max"])
    np.testing.assert_allclose(log_std, clipped, rtol=0, atol=ATOL)
    return dict(feeds, action=action, mean=mean, log_std=log_std)


@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize("which", ["meta", "sac"])
def test_actor_parity(which: str, batch: int, request: pytest.FixtureRequest) -> None:
    _check_actor(request.getfixturevalue(which).dir, batch, seed=batch)


def _check_encoder(d: Path, batch: int, seed: int = 0) -> np.ndarray:
    """Assert encoder.onnx of export ``d`` matches ``Policy.encode`` on context rows built by
    ``Policy.context`` from random raw transitions; returns the ONNX var."""
    pol = inference.Policy.load(d)
    rng = np.random.default_rng(seed)
    obs, nxt = rng.normal(0.0, 1.0, (2, batch, OBS))
    act = rng.uniform(-1.0, 1.0, (batch, ACT))
    ctx = pol.context(obs, act, rng.normal(0.0, 1.0, batch), nxt).astype(np.float32)
    mu, var = _session(d / "encoder.onnx").run(["mu", "var"], {"context": ctx})
    ref_mu, ref_var = pol.encode(ctx)
    assert mu.shape == var.shape == (batch, pol.latent_size) and mu.dtype == np.float32
    assert np.abs(ref_mu).max() > 0.05
    np.testing.assert_allclose(mu, ref_mu, rtol=0, atol=ATOL)
    np.testing.assert_allclose(var, ref_var, rtol=0, atol=ATOL)
    # The caller's product of Gaussians over the ONNX outputs gives the numpy posterior mean.
    post_mu, _ = inference.product_of_gaussians(mu, var)
    np.testing.assert_allclose(post_mu, pol.infer_latent(ctx), rtol=0, atol=ATOL)
    return var


@pytest.mark.parametrize("batch", [1, 7])
def test_encoder_parity(meta: types.SimpleNamespace, batch: int) -> None:
    _check_encoder(meta.dir, batch, seed=10 + batch)


def test_encoder_min_var(meta: types.SimpleNamespace, tmp_path: Path) -> None:
    """var = softplus(raw) + the manifest's min_var (large here, so that it shows)."""
    d = _edited(meta.dir, tmp_path / "e", lambda m: m["networks"]["encoder"].update(min_var=0.25))
    assert _manifest(d)["onnx"]["encoder"]["min_var"] == 0.25
    assert _check_encoder(d, 7).min() > 0.25


def test_log_std_clipped_as_trained(meta: types.SimpleNamespace, tmp_path: Path) -> None:
    """log_std follows the trained flax Actor's clip, with the bounds of the manifest, in the
    ONNX graph and in numpy inference."""
    lo, hi = -0.2, 0.15
    d = _edited(
        meta.dir,
        tmp_path / "e",
        lambda m: m["networks"]["actor"].update(log_std_min=lo, log_std_max=hi),
    )
    assert _manifest(d)["onnx"]["actor"]["log_std_min"] == lo
    out = _check_actor(d, 7)
    pol = inference.Policy.load(d)
    raw = pol.actor(np.concatenate([pol.normalize(out["obs"]), out["z"]], -1))[..., 12:]
    assert (raw < lo).any() and (raw > hi).any() and ((raw > lo) & (raw < hi)).any()
    _, clipped = pol.mean_log_std(out["obs"], out["z"])
    np.testing.assert_allclose(clipped, np.clip(raw, lo, hi), rtol=0, atol=1e-12)
    flax_actor = meta.nets.actor.clone(log_std_min=lo, log_std_max=hi)
    obs = jnp.asarray(inference.Policy.load(d).normalize(out["obs"]), jnp.float32)
    mean, log_std = flax_actor.apply(meta.actor, obs, jnp.asarray(out["z"]))
    np.testing.assert_allclose(out["log_std"], np.asarray(log_std), rtol=0, atol=ATOL)
    np.testing.assert_allclose(out["mean"], np.asarray(mean), rtol=0, atol=ATOL)


def test_tanh_hidden_layers(meta: types.SimpleNamespace, tmp_path: Path) -> None:
    """The graph follows the manifest's activations (numpy inference reads the same list)."""

    def to_tanh(m: dict[str, Any]) -> None:
        for layer in m["networks"]["actor"]["layers"][:-1]:
            layer["activation"] = "tanh"

    d = _edited(meta.dir, tmp_path / "e", to_tanh)
    ops = [n.op_type for n in onnx.load(str(d / "actor.onnx")).graph.node]
    layers = _manifest(d)["networks"]["actor"]["layers"]
    assert ops.count("Tanh") == len(layers) and "Relu" not in ops  # hidden + the action's
    _check_actor(d, 7)


def _io(values: Any) -> list[dict[str, Any]]:
    return [{"name": v.name, "shape": list(v.shape), "dtype": "float32"} for v in values]


def test_manifest_entries(meta: types.SimpleNamespace, sac: types.SimpleNamespace) -> None:
    for ex, graphs in ((meta, ["actor", "encoder"]), (sac, ["actor"])):
        m = _manifest(ex.dir)
        entry = m["onnx"]
        files = sorted(f"{g}.onnx" for g in graphs)
        assert sorted(p.name for p in ex.dir.iterdir()) == [*files, "manifest.json", "params.npz"]
        assert entry["opset"] == export.ONNX_OPSET and entry["dtype"] == "float32"
        assert sorted(k for k in entry if isinstance(entry[k], dict)) == graphs
        for g in graphs:
            assert entry[g]["file"] == f"{g}.onnx"
            model = onnx.load(str(ex.dir / entry[g]["file"]))
            assert [o.version for o in model.opset_import] == [export.ONNX_OPSET]
            assert model.producer_name == "faultquad"
            sess = _session(ex.dir / entry[g]["file"])
            assert entry[g]["inputs"] == _io(sess.get_inputs())
            assert entry[g]["outputs"] == _io(sess.get_outputs())
        latent = m["latent_size"]
        actor = entry["actor"]
        expected_in = [("obs", OBS)] + ([("z", latent)] if latent else [])
        assert [(x["name"], x["shape"]) for x in actor["inputs"]] == [
            (n, ["batch", k]) for n, k in expected_in
        ]
        assert [x["name"] for x in actor["outputs"]] == ["action", "mean", "log_std"]
        assert (actor["log_std_min"], actor["log_std_max"]) == inference.LOG_STD_BOUNDS
        inference.Policy.load(ex.dir)  # the entry does not disturb numpy inference
    enc = _manifest(meta.dir)["onnx"]["encoder"]
    pol = inference.Policy.load(meta.dir)
    assert enc["inputs"][0] == {"name": "context", "shape": ["batch", pol.context_dim],
                                "dtype": "float32"}  # fmt: skip
    assert [(x["name"], x["shape"]) for x in enc["outputs"]] == [
        ("mu", ["batch", pol.latent_size]),
        ("var", ["batch", pol.latent_size]),
    ]
    assert enc["min_var"] == pol.min_var and "Policy.context" in enc["context"]
    assert _manifest(sac.dir)["latent_size"] == 0


def test_export_onnx_in_place(tmp_path: Path) -> None:
    d, *_ = tiny_sac_export(tmp_path / "p", seed=5)
    params, before = (d / "params.npz").read_bytes(), _manifest(d)
    assert export.export_onnx(d / "manifest.json") == d
    after = _manifest(d)
    assert (d / "params.npz").read_bytes() == params
    assert {k: v for k, v in after.items() if k != "onnx"} == before
    graph = (d / "actor.onnx").read_bytes()
    export.export_onnx(d)  # again: the same graph and manifest, no temp files left
    assert (d / "actor.onnx").read_bytes() == graph and _manifest(d) == after
    assert sorted(p.name for p in d.iterdir()) == ["actor.onnx", "manifest.json", "params.npz"]
    # A new npz export from a manifest read back drops its stale onnx entry.
    with np.load(d / "params.npz") as z:
        actor = export.unflatten_params({k: z[k] for k in z.files}, "actor")
    re = export.export_policy(tmp_path / "re", actor, None, after)
    assert "onnx" not in _manifest(re) and not list(re.glob("*.onnx"))
    with pytest.raises(ValueError, match="export format"):
        export.export_policy(tmp_path / "bad", actor, None, after, export_format="tflite")


def _fake_train(monkeypatch: pytest.MonkeyPatch, ex: types.SimpleNamespace) -> None:
    """``faultquad.agents.pearl.train.load_run_policy`` returning ``ex``'s params and training
    manifest."""
    fake = types.ModuleType("faultquad.agents.pearl.train")
    m = _manifest(ex.dir)
    keep = ("method", "action", "observation_normalization", "generator", "env", "networks")
    fake.load_run_policy = lambda run_dir, seed_index=0, step=None: (
        ex.actor, ex.encoder, {k: m[k] for k in keep}
    )  # fmt: skip
    monkeypatch.setitem(sys.modules, "faultquad.agents.pearl.train", fake)


def test_cli_format_onnx(
    meta: types.SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    _fake_train(monkeypatch, meta)
    run = tmp_path / "run"
    run.mkdir()
    files = ["actor.onnx", "encoder.onnx", "manifest.json", "params.npz"]
    assert export.main([str(run), str(tmp_path / "o"), "--format", "onnx"]) == 0
    assert "actor.onnx" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == files
    _check_actor(tmp_path / "o", 3)
    # The default format stays npz.
    assert export.main([str(run), str(tmp_path / "n")]) == 0
    assert sorted(p.name for p in (tmp_path / "n").iterdir()) == files[2:]
    assert "onnx" not in _manifest(tmp_path / "n")
    # An existing export: converted into a copy with --format onnx, refused without it.
    assert export.main([str(tmp_path / "n"), str(tmp_path / "c"), "--format", "onnx"]) == 0
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == files
    assert _manifest(tmp_path / "c")["onnx"] == _manifest(tmp_path / "o")["onnx"]
    cmd = [sys.executable, "-m", "faultquad.export", str(tmp_path / "n"), str(tmp_path / "s")]
    r = subprocess.run([*cmd, "--format", "onnx"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s" / "actor.onnx").read_bytes() == (
        tmp_path / "c" / "actor.onnx"
    ).read_bytes()
    capsys.readouterr()
    assert export.main([str(tmp_path / "n"), str(tmp_path / "x")]) == 2
    assert "already an export" in capsys.readouterr().err
    argv = [str(tmp_path / "n"), str(tmp_path / "x"), "--step", "3"]
    assert export.main(argv) == 2  # an export has no checkpoints to pick from
    assert "--step needs a run" in capsys.readouterr().err
    assert export.main([str(tmp_path / "n"), str(tmp_path / "n" / "in"), "--format", "onnx"]) == 2
    assert "outside the export directory" in capsys.readouterr().err
    assert export.main([str(tmp_path / "n"), str(tmp_path / "c"), "--format", "onnx"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_dynamics_model_refused(
    meta: types.SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    mb = tmp_path / "mb"
    mb.mkdir()
    (mb / "params.npz").write_bytes((meta.dir / "params.npz").read_bytes())
    (mb / "manifest.json").write_text(
        json.dumps({"format": inference.MB_FORMAT_NAME, "method": "grbal"})
    )
    with pytest.raises(inference.ExportFormatError, match="dynamics model.*no policy network"):
        export.export_onnx(mb, tmp_path / "o")
    assert export.main([str(mb), str(tmp_path / "o"), "--format", "onnx"]) == 2
    assert "sampling MPC" in capsys.readouterr().err
    # A GrBAL run is refused before any checkpoint is looked for.
    run = tmp_path / "grbal_run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"method": "grbal"}))
    assert export.main([str(run), str(tmp_path / "o"), "--format", "onnx"]) == 2
    err = capsys.readouterr().err
    assert "no policy network" in err and "checkpoint" not in err
    assert not (tmp_path / "o").exists()


def test_missing_onnx_package(
    meta: types.SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    hint = r'pip install "faultquad\[deploy\]"'
    with pytest.raises(ImportError, match=hint):
        export.export_onnx(meta.dir, tmp_path / "o")
    assert export.main([str(meta.dir), str(tmp_path / "o"), "--format", "onnx"]) == 2
    assert 'pip install "faultquad[deploy]"' in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
