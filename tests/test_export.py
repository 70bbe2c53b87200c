"""Export round trip of the real Actor / ContextEncoder and numpy inference parity."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_exports import random_params

from faultquad.agents.pearl import networks as pn
from faultquad.envs import robot
from faultquad.export import export, inference

OBS, ACT, LATENT = 37, 12, 5
MANIFEST = {
    "action": {"mode": "residual", "bound": [0.2, 0.4, 0.4]},
    "generator": {"t_swing": 0.2, "l_span": 0.05},
}


@pytest.fixture(scope="module")
def nets_and_params() -> tuple[pn.PearlNetworks, types.SimpleNamespace]:
    nets = pn.make_networks(OBS, ACT, latent_size=LATENT)
    actor = random_params(nets.actor, jnp.zeros((1, OBS)), jnp.zeros((1, LATENT)))
    encoder = random_params(nets.encoder, jnp.zeros((1, nets.context_dim)), seed=1)
    return nets, types.SimpleNamespace(actor=actor, encoder=encoder)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, nets_and_params) -> Path:
    _, p = nets_and_params
    return export.export_policy(
        tmp_path_factory.mktemp("exp") / "policy", p.actor, p.encoder, MANIFEST
    )


def test_manifest_contents(exported: Path) -> None:
    assert sorted(x.name for x in exported.iterdir()) == ["manifest.json", "params.npz"]
    m = json.loads((exported / "manifest.json").read_text())
    assert m["format"] == "faultquad-policy" and m["package_version"]
    assert m["latent_size"] == LATENT
    assert m["observation"]["size"] == OBS and m["observation"]["layout"][-1]["stop"] == OBS
    assert m["action"]["joint_order"] == list(robot.JOINT_NAMES)
    assert m["action"]["mode"] == "residual"
    assert m["action"]["bound"] == [0.2, 0.4, 0.4] * 4
    assert m["generator"] == MANIFEST["generator"]
    layers = m["networks"]["actor"]["layers"]
    assert [ly["out"] for ly in layers] == [300, 300, 300, 2 * ACT]
    assert layers[0]["in"] == OBS + LATENT
    assert [ly["activation"] for ly in layers] == ["relu"] * 3 + ["linear"]
    enc = m["networks"]["encoder"]
    assert [ly["out"] for ly in enc["layers"]] == [200, 200, 200, 2 * LATENT]
    assert enc["context_dim"] == 2 * OBS + ACT + 1 and enc["min_var"] == 1e-6
    with np.load(exported / "params.npz") as z:
        assert "actor/params/mlp/hidden_0/kernel" in z.files
        assert "encoder/params/mlp/out/bias" in z.files


def test_actor_parity(exported: Path, nets_and_params) -> None:
    nets, p = nets_and_params
    pol = inference.Policy.load(exported)
    rng = np.random.default_rng(0)
    obs = rng.normal(0, 1, (16, OBS)).astype(np.float32)
    z = rng.normal(0, 1, (16, LATENT)).astype(np.float32)
    det = jax.jit(lambda a, o, zz: pn.policy_deterministic(nets, a, o, zz))
    ref = np.asarray(det(p.actor, jnp.asarray(obs), jnp.asarray(z)))
    got = pol.act(obs, z)
    assert got.shape == (16, ACT) and got.dtype == np.float32
    assert 0.05 < np.abs(ref).mean() < 0.95  # neither ~0 nor saturated: a real check
    assert np.max(np.abs(got - ref)) <= 1e-5
    # Single observation, shared z; z=None is the prior mean.
    one = pol.act(obs[0], z[0])
    assert one.shape == (ACT,)
    np.testing.assert_allclose(one, ref[0], atol=1e-5)
    ref0 = det(p.actor, jnp.asarray(obs), jnp.zeros((16, LATENT)))
    np.testing.assert_allclose(pol.act(obs), np.asarray(ref0), atol=1e-5)
    with pytest.raises(ValueError, match="obs must be"):
        pol.act(np.zeros(36), z[0])


def test_latent_parity(exported: Path, nets_and_params) -> None:
    nets, p = nets_and_params
    pol = inference.Policy.load(exported)
    rng = np.random.default_rng(1)
    ctx = rng.normal(0, 1, (3, 40, nets.context_dim)).astype(np.float32)
    mask = rng.random((3, 40)) > 0.3
    post = jax.jit(lambda e, c, m: pn.infer_posterior(nets, e, c, m))
    mu, var = post(p.encoder, jnp.asarray(ctx), jnp.asarray(mask))
    gmu, gvar = pol.posterior(ctx, mask)
    assert np.abs(np.asarray(mu)).max() > 0.05
    np.testing.assert_allclose(gmu, np.asarray(mu), atol=1e-5)
    np.testing.assert_allclose(gvar, np.asarray(var), rtol=1e-4, atol=1e-7)
    z = pol.infer_latent(ctx[0])
    assert z.shape == (LATENT,)
    mu0, _ = post(p.encoder, jnp.asarray(ctx[:1]), jnp.ones((1, 40)))
    mu0 = mu0[0]
    np.testing.assert_allclose(z, np.asarray(mu0), atol=1e-5)
    # Empty context = prior.
    np.testing.assert_array_equal(pol.infer_latent(np.zeros((0, nets.context_dim))), 0.0)


def test_joint_targets(exported: Path) -> None:
    pol = inference.Policy.load(exported)
    q_ref = robot.J_INIT + 0.05
    a = np.linspace(-1.5, 1.5, ACT)
    bound = np.tile([0.2, 0.4, 0.4], 4)
    expected = np.clip(
        q_ref + bound * np.clip(a, -1, 1), robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]
    )
    np.testing.assert_allclose(pol.joint_targets(a, q_ref), expected, atol=1e-6)
    with pytest.raises(ValueError, match="q_ref"):
        pol.joint_targets(a)


def test_sac_absolute_export(tmp_path: Path) -> None:
    nets = pn.make_networks(OBS, ACT, latent_size=0, actor_hidden=(32, 32))
    actor = random_params(nets.actor, jnp.zeros((1, OBS)), seed=2)
    out = export.export_policy(
        tmp_path / "sac", actor, None, {"action": {"mode": "absolute", "bound": [0.2, 0.7, 0.7]}}
    )
    pol = inference.Policy.load(out / "manifest.json")
    assert pol.latent_size == 0 and pol.encoder is None
    obs = np.random.default_rng(3).normal(0, 1, (4, OBS)).astype(np.float32)
    ref = np.asarray(pn.policy_deterministic(nets, actor, jnp.asarray(obs), None))
    assert np.max(np.abs(pol.act(obs) - ref)) <= 1e-5
    a = np.full(ACT, 0.5)
    np.testing.assert_allclose(
        pol.joint_targets(a), robot.J_INIT + 0.5 * np.tile([0.2, 0.7, 0.7], 4), atol=1e-6
    )


def test_export_path_errors(tmp_path: Path, nets_and_params) -> None:
    _, p = nets_and_params
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not empty"):
        export.export_policy(full, p.actor, p.encoder, MANIFEST)
    assert (full / "keep.txt").exists()
    out = export.export_policy(full, p.actor, p.encoder, MANIFEST, overwrite=True)
    assert sorted(x.name for x in out.iterdir()) == ["manifest.json", "params.npz"]
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]  # no temp left
    empty = tmp_path / "empty"
    empty.mkdir()
    export.export_policy(empty, p.actor, p.encoder, MANIFEST)  # an empty dir is fine
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(FileExistsError, match="not a directory"):
        export.export_policy(afile, p.actor, p.encoder, MANIFEST, overwrite=True)
    with pytest.raises(ValueError, match="action.mode"):
        export.export_policy(tmp_path / "bad", p.actor, p.encoder, {"action": {}})
    with pytest.raises(ValueError, match="latent"):
        export.export_policy(tmp_path / "bad", p.actor, None, MANIFEST)  # actor expects z
    assert not (tmp_path / "bad").exists()


def test_load_errors(tmp_path: Path, exported: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        inference.Policy.load(tmp_path / "nope")
    d = tmp_path / "nomanifest"
    d.mkdir()
    (d / "params.npz").write_bytes((exported / "params.npz").read_bytes())
    with pytest.raises(FileNotFoundError, match="manifest.json is missing"):
        inference.Policy.load(d)
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(inference.ExportFormatError, match="not valid JSON"):
        inference.Policy.load(d)
    m = json.loads((exported / "manifest.json").read_text())
    m["networks"]["actor"]["layers"][0]["name"] = "params/mlp/missing"
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(inference.ExportFormatError, match="missing"):
        inference.Policy.load(d)


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_manifest_layout_is_the_env_layout(exported: Path) -> None:
    """The manifest's observation layout is the env's (faultquad.envs.layout), in the stored
    format, and the export module reads it without importing jax."""
    from faultquad.envs import env as fq_env

    layout = json.loads((exported / "manifest.json").read_text())["observation"]["layout"]
    assert [f["name"] for f in layout] == [
        "base_lin_vel", "roll_pitch_yaw", "base_ang_vel", "joint_pos", "joint_vel", "foot_contact"
    ]  # fmt: skip
    spans = [slice(f["start"], f["stop"]) for f in layout]
    assert spans == list(fq_env.OBS_SLICES.values()) and spans[-1].stop == fq_env.OBS_SIZE
    assert layout[0]["frame"] == "base" and layout[-1]["order"] == "FL FR HL HR"
    r = _run("import sys, faultquad.export.export; print('jax' in sys.modules)")
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr


def test_inference_does_not_import_jax(exported: Path, tmp_path: Path) -> None:
    code = textwrap.dedent(f"""
        import sys
        import faultquad.export.inference as inf
        p = inf.Policy.load({str(exported)!r})
        p.act([0.0] * 37, p.infer_latent([[0.0] * p.context_dim] * 3))
        bad = sorted(m for m in sys.modules
                     if m.split(".")[0] in ("jax", "jaxlib", "flax", "mujoco", "optax"))
        assert not bad, bad
        print("ok")
    """)
    r = _run(code)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
    # As a standalone file copied away from the package.
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "policy_infer.py").write_text(Path(inference.__file__).read_text())
    r = _run(
        f"import sys; sys.path.insert(0, {str(alone)!r}); import policy_infer as m; "
        f"print(m.Policy.load({str(exported)!r}).act([0.0] * 37).shape); "
        "assert 'faultquad' not in sys.modules and 'jax' not in sys.modules"
    )
    assert r.returncode == 0 and "(12,)" in r.stdout, r.stderr


def test_cli(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys, nets_and_params) -> None:
    _, p = nets_and_params
    with pytest.raises(SystemExit):
        export.main([str(tmp_path / "no_run"), str(tmp_path / "out")])
    run = tmp_path / "run"
    run.mkdir()
    fake = types.ModuleType("faultquad.agents.pearl.train")

    def missing(run_dir: Path, seed_index: int = 0, step: int | None = None):
        raise FileNotFoundError(f"{run_dir}/checkpoints")

    fake.load_run_policy = missing
    monkeypatch.setitem(sys.modules, "faultquad.agents.pearl.train", fake)
    assert export.main([str(run), str(tmp_path / "out")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    seen = []

    def fake_policy(run_dir: Path, seed_index: int = 0, step: int | None = None):
        seen.append(seed_index if step is None else (seed_index, step))
        return p.actor, p.encoder, MANIFEST

    fake.load_run_policy = fake_policy
    assert export.main([str(run), str(tmp_path / "out")]) == 0
    assert seen == [0]
    assert inference.Policy.load(tmp_path / "out").latent_size == LATENT
    assert export.main([str(run), str(tmp_path / "out")]) == 2  # exists, no --overwrite
    assert "not empty" in capsys.readouterr().err
    assert export.main([str(run), str(tmp_path / "out"), "--overwrite", "--seed-index", "1"]) == 0
    assert seen == [0, 0, 1]
    argv = [str(run), str(tmp_path / "out"), "--overwrite", "--seed-index", "1", "--step", "4"]
    assert export.main(argv) == 0 and seen[-1] == (1, 4)  # --step reaches the loader
    with pytest.raises(SystemExit):  # a negative iteration is refused before any load
        export.main([str(run), str(tmp_path / "neg"), "--step", "-1"])
    assert "--step -1" in capsys.readouterr().err and not (tmp_path / "neg").exists()
    assert export.main([str(run), str(run / "inside")]) == 2  # OUT inside RUN_DIR
    assert "outside the run directory" in capsys.readouterr().err


def test_numpy_log_std_bounds_default_to_the_trained_actors() -> None:
    """An export whose manifest names no log-std bounds is clipped like the trained actor."""
    from faultquad.agents.pearl.losses import AgentConfig

    cfg = AgentConfig()
    assert (cfg.log_std_min, cfg.log_std_max) == inference.LOG_STD_BOUNDS


def test_exports_get_the_umask_mode(tmp_path: Path, nets_and_params) -> None:
    """Not mkdtemp's / mkstemp's private 0700 / 0600: others may read an export."""
    _, p = nets_and_params
    old = os.umask(0o022)
    try:
        out = export.export_policy(tmp_path / "policy", p.actor, p.encoder, MANIFEST)
        export.export_onnx(out)  # in place: .onnx files and manifest through temporary files
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    files = sorted(out.iterdir())
    assert {f.name for f in files} >= {"manifest.json", "params.npz", "actor.onnx"}
    assert {f.name: stat.S_IMODE(f.stat().st_mode) for f in files} == {f.name: 0o644 for f in files}
