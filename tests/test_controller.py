"""faultquad.export.inference.Controller: protocols, lock hints, manifest checks, numpy-only
import, and the same q_des as the JAX policy path on the same observations.

The observations come from a short plain-MuJoCo rollout of the controller itself
(faultquad.play); the JAX reference recomputes every step from them with the package's JAX
pieces (gait, networks, actions, replay.transition_to_context), as evaluate and the env do.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_exports import RecordingController, tiny_policy_export

from faultquad import play
from faultquad.agents.pearl import networks as pn
from faultquad.agents.pearl.replay import transition_to_context
from faultquad.envs import actions, gait, robot
from faultquad.envs.layout import OBS_SLICES
from faultquad.eval.sources import load_export_source
from faultquad.export import inference

EXPLORE_STEPS = 10
LOCK = "FL_knee:0.3"  # strikes mid-rollout: the generator's reference leg goes FL -> FR


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_policy_export(tmp_path_factory.mktemp("ctl") / "policy")[0]


def _random_inputs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 0.5, (n, 37)).astype(np.float32)
    force = rng.uniform(0.0, 60.0, (n, 4)).astype(np.float32)
    return obs, force, rng.normal(0.0, 1.0, n)


def _jax_q_des(exported: Path, log: list[dict], protocol: str, k_online: int) -> np.ndarray:
    """q_des of every logged step by the JAX path: the env's generator sequence, evaluate's
    posterior (infer_posterior of the context rows), the deterministic actor, the action map."""
    src = load_export_source(exported)
    net, cfg = src.agent.networks, src.env_config
    actor = jax.tree.map(lambda x: x[0], src.params.actor)
    encoder = jax.tree.map(lambda x: x[0], src.params.encoder)
    offset, scale = jnp.asarray(src.params.obs_offset), jnp.asarray(src.params.obs_scale)

    @jax.jit
    def act_step(state, lock, t, force, obs, z):
        state = gait.set_reference_leg(state, lock, t, cfg.gait)
        yaw = obs[OBS_SLICES["rpy"]][2]
        state, q_ref = gait.reference_targets(state, t, force, cfg.gait, yaw)
        a = pn.policy_deterministic(net, actor, (obs - offset) * scale, z)
        return state, a, actions.joint_targets(a, q_ref, cfg.action)

    row = jax.jit(
        lambda o, a, r, o2: transition_to_context((o - offset) * scale, a, r, (o2 - offset) * scale)
    )
    posterior = jax.jit(lambda c, m: pn.infer_posterior(net, encoder, c, m)[0])
    state = gait.init_gait_state(jnp.asarray(log[0]["lock"]), 0.0)
    t = jnp.float32(0.0)
    rows, acts, out = [], [], []
    for k, rec in enumerate(log):
        if k > 0:
            rows.append(row(log[k - 1]["obs"], acts[-1], jnp.float32(rec["reward"]), rec["obs"]))
        if protocol == "explore":
            ctx = rows[:EXPLORE_STEPS] if k >= EXPLORE_STEPS else []
        else:
            ctx = rows[-k_online:]
        if ctx:
            pad = (k_online if protocol == "online" else EXPLORE_STEPS) - len(ctx)
            c = jnp.concatenate([jnp.stack(ctx), jnp.zeros((pad, net.context_dim))])
            z = posterior(c, jnp.arange(len(c)) < len(ctx))
        else:
            z = jnp.zeros(net.latent_size)
        state, a, q = act_step(state, jnp.asarray(rec["lock"]), t, rec["force"], rec["obs"], z)
        acts.append(a)
        out.append(np.asarray(q))
        t = t + 0.02
    return np.stack(out)


@pytest.mark.parametrize("protocol", ["explore", "online"])
def test_controller_matches_the_jax_policy_path(exported: Path, protocol: str):
    ctl = RecordingController(
        inference.Policy.load(exported), protocol, explore_steps=EXPLORE_STEPS
    )
    cfg = load_export_source(exported).env_config
    sim = play.MujocoSim(cfg, play.parse_lock(LOCK))
    result = play.rollout(ctl, sim, seconds=0.8)
    assert result.steps_run == 40 and not result.fallen.any()
    log = ctl.log
    q_np = np.stack([r["q"] for r in log])
    q_jax = _jax_q_des(exported, log, protocol, ctl.online_context)
    assert np.abs(q_np - q_jax).max() <= 1e-5
    # A real check: the residual and z matter, the lock struck and the reference leg switched.
    assert np.abs(np.stack([r["a"] for r in log])).mean() > 0.03
    zs = np.stack([r["z"] for r in log])
    last = log[-1]
    assert np.abs(ctl.policy.act(last["obs"], last["z"]) - ctl.policy.act(last["obs"])).max() > 1e-3
    assert not log[0]["lock"].any() and log[-1]["lock"].any()
    assert ctl.generator.ref_leg == 1
    if protocol == "explore":
        np.testing.assert_array_equal(zs[:EXPLORE_STEPS], 0.0)
        np.testing.assert_array_equal(zs[EXPLORE_STEPS:], np.broadcast_to(zs[-1], zs[10:].shape))
    else:
        assert np.abs(np.diff(zs[1:], axis=0)).max() > 1e-3  # z moves with the context


def test_explore_protocol_steps_and_reward_argument(exported: Path):
    ctl = inference.Controller.load(exported, "explore", explore_steps=3)
    pol = ctl.policy
    obs, force, rew = _random_inputs(6)
    ctl.reset()
    assert ctl.phase == "explore"
    ctl.step(obs[0], force[0])  # no reward needed on the first step
    with pytest.raises(ValueError, match="needs reward"):
        ctl.step(obs[1], force[1])
    phases = []
    for k in range(1, 6):
        phases.append(ctl.phase)  # the phase step k runs in
        ctl.step(obs[k], force[k], rew[k - 1] if k <= 3 else None)  # none needed after
    assert phases == ["explore", "explore", "act", "act", "act"]
    acts = [pol.act(obs[0])]  # the deterministic prior-mean actions of the exploration
    acts += [pol.act(obs[k]) for k in (1, 2)]
    ctx = pol.context(obs[:3], np.stack(acts), rew[:3], obs[1:4])
    np.testing.assert_allclose(ctl.z, pol.infer_latent(ctx), atol=1e-6)
    t = np.float32(0.0)
    for _ in range(6):
        t = np.float32(t + np.float32(0.02))  # float32 accumulation, as the env's
    assert ctl.steps == 6 and ctl.time == t
    ctl.reset("HR_knee")
    assert ctl.steps == 0 and ctl.phase == "explore" and not ctl.z.any()
    bad = obs[0].copy()
    bad[4] = np.nan
    with pytest.raises(ValueError, match=r"obs has non-finite entries at \[4\]"):
        ctl.step(bad, force[0])
    with pytest.raises(ValueError, match="foot_force has non-finite"):
        ctl.step(obs[0], np.array([1.0, np.inf, 0.0, 0.0]))
    assert ctl.steps == 0  # nothing was stepped


def test_online_protocol_uses_the_newest_transitions(exported: Path):
    ctl = inference.Controller.load(exported, "online", online_context=2)
    pol = ctl.policy
    obs, force, rew = _random_inputs(6, seed=1)
    zs, acts = [], []
    for k in range(6):
        ctl.step(obs[k], force[k], None if k == 0 else rew[k - 1])
        zs.append(ctl.z)
        acts.append(ctl.action)
    np.testing.assert_array_equal(zs[0], 0.0)  # the prior before any transition
    for k in range(1, 6):  # the posterior of transitions max(0, k-2) .. k-1
        j = np.arange(max(0, k - 2), k)
        ctx = pol.context(obs[j], np.stack(acts)[j], rew[j], obs[j + 1])
        np.testing.assert_allclose(zs[k], pol.infer_latent(ctx), atol=1e-6)
    assert np.abs(zs[5] - zs[4]).max() > 1e-3


def test_lock_hints(exported: Path):
    ctl = inference.Controller.load(exported)
    names = np.asarray(ctl.joint_names)
    np.testing.assert_array_equal(names[ctl.lock_mask("FL_hip+HR_knee")], ["FL_hip", "HR_knee"])
    np.testing.assert_array_equal(ctl.lock_mask(["HR_knee"]), ctl.lock_mask("HR_knee"))
    assert not ctl.lock_mask(None).any() and not ctl.lock_mask("none").any()
    mask = np.zeros(12, bool)
    mask[1] = True
    ctl.reset(mask)
    obs, force, _ = _random_inputs(1)
    ctl.step(obs[0], force[0])
    assert ctl.generator.ref_leg == 1  # FL locked: FR is the reference
    ctl.reset()
    ctl.step(obs[0], force[0])
    assert ctl.generator.ref_leg == 0
    for bad in ("HR_kne", "HR_knee@1.2", ["FL_hip", "x"]):
        with pytest.raises(ValueError, match="unknown motor"):
            ctl.lock_mask(bad)
    with pytest.raises(ValueError, match=r"\(12,\) bool"):
        ctl.lock_mask(np.zeros(4, bool))
    with pytest.raises(ValueError, match="protocol"):
        inference.Controller.load(exported, "adaptive")
    with pytest.raises(ValueError, match="obs must be"):
        ctl.step(obs[0][:30], force[0])


def test_manifest_requirements(exported: Path, tmp_path: Path):
    manifest = json.loads((exported / "manifest.json").read_text())
    ctl = inference.Controller.load(exported)
    assert ctl.ctrl_dt == 0.02 and ctl.kp.shape == (12,) and ctl.kd.shape == (12,)
    assert ctl.gait_config == gait.GaitConfig() and ctl.online_context == 4
    np.testing.assert_array_equal(ctl.torque_limit, robot.TORQUE_LIMIT)  # N·m, per joint
    np.testing.assert_array_equal(ctl.speed_limit, robot.SPEED_LIMIT)  # rad/s
    for drop, missing in (("generator", "generator"), ("env", "env.ctrl_dt")):
        d = tmp_path / drop
        d.mkdir()
        (d / "params.npz").write_bytes((exported / "params.npz").read_bytes())
        m = {k: v for k, v in manifest.items() if k != drop}
        if drop == "generator":
            m["env"] = {k: v for k, v in m["env"].items() if k != "gait"}
        (d / "manifest.json").write_text(json.dumps(m))
        inference.Policy.load(d)  # still a fine policy
        with pytest.raises(inference.ExportFormatError, match=missing):
            inference.Controller.load(d)
    mb = tmp_path / "mb"
    mb.mkdir()
    (mb / "params.npz").write_bytes((exported / "params.npz").read_bytes())
    (mb / "manifest.json").write_text(json.dumps({"format": inference.MB_FORMAT_NAME}))
    with pytest.raises(inference.ExportFormatError, match="dynamics-model"):
        inference.Controller.load(mb)


def test_controller_runs_without_jax(exported: Path):
    code = (
        "import sys; import faultquad.export.inference as inf\n"
        f"c = inf.Controller.load({str(exported)!r}, 'online')\n"
        "c.reset('FL_knee')\n"
        "for k in range(3): q = c.step([0.0] * 37, [30.0] * 4, None if k == 0 else 0.5)\n"
        "assert q.shape == (12,) and c.z.shape == (c.policy.latent_size,)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('jax', 'jaxlib', 'flax', 'mujoco', 'optax'))\n"
        "assert not bad, bad\n"
        "print('ok')"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_keep_latent_holds_the_explored_z_from_the_first_step(exported: Path):
    """The paper's protocol in one object: explore, then reset(keep_latent=True) acts with the
    posterior mean of the exploration from step 0 and collects nothing more."""
    ctl = inference.Controller.load(exported, "explore", explore_steps=3)
    obs, force, rew = _random_inputs(8, seed=3)
    ctl.reset()
    for k in range(4):  # 3 transitions collected; step 3 computes z from them
        ctl.step(obs[k], force[k], rew[k - 1] if k else None)
    z = ctl.z.copy()
    assert ctl.phase == "act" and np.any(z != 0)
    ctl.reset("HR_knee", keep_latent=True)
    assert ctl.phase == "act" and ctl.steps == 0
    for k in range(4, 8):
        ctl.step(obs[k], force[k])  # no reward needed: nothing is collected
        np.testing.assert_array_equal(ctl.z, z)
    np.testing.assert_array_equal(ctl.posterior_mean(), z)
    ctl.reset()  # a plain reset forgets it
    assert ctl.phase == "explore" and not ctl.z.any()
    online = inference.Controller.load(exported, "online")
    with pytest.raises(ValueError, match="explore protocol only"):
        online.reset(keep_latent=True)
