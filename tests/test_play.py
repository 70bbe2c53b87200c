"""faultquad.play: the CLI, its refusals, play's MuJoCo-C step against the MJX env's, and the
numpy controller in MuJoCo C against the JAX policy in MJX (faultquad.eval.sweep), same export.

The export has random 16-unit networks (tests/tiny_exports.py) and no initial joint noise, so
play's reset and evaluate's are the same state whatever their rng keys.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_exports import RecordingController, tiny_policy_export

from faultquad import play
from faultquad.envs import env as fq_env
from faultquad.envs import faults, gait
from faultquad.envs.layout import OBS_SLICES
from faultquad.eval import agents, figures, sources, sweep
from faultquad.export import inference

LOCK = "FL_knee:0.5"  # a lock mid-episode: the reference leg switches FL -> FR
X_TOLERANCE = 0.01  # m, x-distance of MuJoCo C vs MJX over 2 s (measured: ~1e-6 m)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # the generator's heading feedback on, so play and the env must both feed it the yaw
    gait_cfg = gait.GaitConfig(yaw_stride_gain=2.0)
    env = fq_env.EnvConfig(init_joint_noise=0.0, gait=gait_cfg)
    return tiny_policy_export(tmp_path_factory.mktemp("play") / "policy", env=env)[0]


def _metric(out: str, label: str) -> float:
    line = next(ln for ln in out.splitlines() if ln.strip().startswith(label))
    return float(line.split()[-1])


def test_cli_one_second_headless_prints_the_metrics(exported: Path, capsys):
    assert play.main([str(exported), "--seconds", "1", "--lock", "HR_knee"]) == 0
    out = capsys.readouterr().out
    assert "lock HR_knee, protocol explore, 1.00 of 1 s" in out
    assert 0.1 < _metric(out, "x-distance (m)") < 1.0  # it walks (0.5 m/s commanded)
    assert 0.9 < _metric(out, "cos θ") <= 1.0
    assert 0.0 <= _metric(out, "yaw (rad)") < 0.5
    assert re.search(r"fell\s+no", out)


def test_a_fall_ends_the_episode_padded_with_the_last_state(tmp_path: Path):
    env = fq_env.EnvConfig(fall_height=0.26)  # 1.6 cm under the standing height: soon "fallen"
    res, values = play.play(tiny_policy_export(tmp_path / "p", env=env)[0], seconds=2.0)
    k = res.steps_run
    assert 0 < k < 100 and values["fall_rate"] == 1.0
    assert res.xy.shape == (101, 2) and res.qpos.shape == (101, 19) and len(res.rewards) == k
    np.testing.assert_array_equal(np.flatnonzero(res.fallen), [k])
    np.testing.assert_array_equal(res.qpos[k:], np.broadcast_to(res.qpos[k], (101 - k, 19)))
    assert res.qpos[k, 2] < 0.26 <= res.qpos[k - 1, 2]


def test_cli_refuses_bad_options(exported: Path, tmp_path: Path, capsys, monkeypatch):
    def err(*argv: str) -> str:
        assert play.main([str(exported), *argv]) == 2
        return capsys.readouterr().err

    assert "unknown motor 'HR_kne'" in err("--lock", "HR_kne")
    assert "outside the joint's range" in err("--lock", "HR_knee@5")
    assert "malformed lock" in err("--lock", "HR_knee:soon")
    assert "one fault" in err("--lock", "test")
    assert "one fault" in err("--lock", "FL_hip,HR_knee")
    assert "not a motor" in err("--key-lock", "tail")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if play.sys.platform.startswith("linux"):
        assert "needs a display" in err("--viewer")

    def no_gl() -> str:
        raise RuntimeError(f"no headless OpenGL backend works; {figures.GL_INSTALL_HINT}")

    monkeypatch.setattr(figures, "gl_backend", no_gl)
    assert "libegl1" in err("--video", str(tmp_path / "out.mp4"))
    mb = tmp_path / "mb"
    mb.mkdir()
    (mb / "params.npz").write_bytes(b"")
    (mb / "manifest.json").write_text(json.dumps({"format": inference.MB_FORMAT_NAME}))
    assert play.main([str(mb)]) == 2  # a broken GrBAL/ReBAL export: a clear error
    assert "not a readable .npz archive" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: --viewer and --video exclude each other
        play.main([str(exported), "--viewer", "--video", "x.mp4"])


def test_viewer_key_locks_the_motor_mid_run(exported: Path, monkeypatch, capsys):
    """The passive viewer's loop with a stand-in viewer: the lock key locks --key-lock at its
    current angle from that step on, and the controller is told."""
    import mujoco.viewer

    class Viewer:  # what launch_passive returns, pressing the lock key at the 10th frame
        def __init__(self, key_callback) -> None:
            self.key_callback, self.frames = key_callback, 0

        def __enter__(self) -> Viewer:
            return self

        def __exit__(self, *exc) -> None:
            return None

        def sync(self) -> None:
            self.frames += 1
            if self.frames == 10:
                self.key_callback(play.VIEWER_LOCK_KEY)

        def is_running(self) -> bool:
            return True

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(
        mujoco.viewer, "launch_passive", lambda m, d, key_callback: Viewer(key_callback)
    )
    res, values = play.play(exported, seconds=0.5, viewer=True, key_lock="FL_knee")
    assert "FL_knee locked" in capsys.readouterr().out
    knee = res.qpos[:, 7 + 2]  # FL_knee
    assert np.ptp(knee[:9]) > 0.05  # moving before the key
    np.testing.assert_allclose(knee[10:], knee[9], atol=0.01)  # held from the lock on
    assert res.steps_run == 25 and values["fall_rate"] == 0.0


@pytest.mark.slow
def test_play_steps_like_the_mjx_env(exported: Path):
    """play's actions replayed in the MJX env: the same observations, foot forces, rewards (each
    term) and reference targets at every step (the env's reward terms, generator and locks)."""
    src = sources.load_export_source(exported)
    fault = play.parse_lock(LOCK)
    ctl = RecordingController(inference.Policy.load(exported), "online")
    res = play.rollout(ctl, play.MujocoSim(src.env_config, fault), seconds=1.0)
    n, log = res.steps_run, ctl.log
    assert n == 50 and not res.fallen.any()
    acts = jnp.asarray(np.stack([r["a"] for r in log]))
    env = fq_env.FaultQuadEnv(src.env_config)

    def observe(k, state, action, stepped, valid):
        info = stepped.info
        keep = ("obs", "reward", "metrics")
        return k + 1, {
            **{f: getattr(stepped, f) for f in keep},
            **{f: info[f] for f in ("foot_force_z", "q_ref", "base_pos")},
        }

    @jax.jit
    def replay(key):
        s0 = env.reset(key, fault)
        return agents.run_episode(env, s0, n, lambda k, s, _: acts[k], observe, 0, key)[0]

    out = jax.tree.map(np.asarray, replay(jax.random.PRNGKey(0))["out"])
    nxt = log[1:]  # what the controller got after each step (the last step's is not logged)
    np.testing.assert_allclose(out["q_ref"], np.stack([r["q_ref"] for r in log]), atol=1e-5)
    np.testing.assert_allclose(out["base_pos"][:, :2], res.xy[1:], atol=1e-5)
    np.testing.assert_allclose(out["obs"][:-1], np.stack([r["obs"] for r in nxt]), atol=1e-4)
    force = np.stack([r["force"] for r in nxt])
    np.testing.assert_allclose(out["foot_force_z"][:-1], force, atol=0.01)  # N
    np.testing.assert_allclose(out["reward"], res.rewards, atol=1e-5)
    np.testing.assert_allclose([r["reward"] for r in nxt], res.rewards[:-1])  # what ctl got
    assert set(res.reward_terms) == set(fq_env.REWARD_TERMS)
    for term, values in res.reward_terms.items():
        env_term = out["metrics"][f"reward/{term}"]
        np.testing.assert_allclose(env_term, values, atol=1e-5, err_msg=term)
    assert np.ptp(res.rewards) > 0.05 and force.max() > 20.0 and (force < 5.0).any()
    # the feedback was exercised: the yaw moved the strides by more than q_ref's tolerance
    assert src.env_config.gait.yaw_stride_gain > 0
    assert np.abs(out["obs"][:, OBS_SLICES["rpy"]][:, 2]).max() > 0.005


@pytest.mark.parametrize("lock", ["none", LOCK, "HR_knee"])  # healthy, a training lock, a test lock
@pytest.mark.slow
def test_numpy_controller_in_mujoco_matches_jax_policy_in_mjx(exported: Path, lock: str):
    """Closed loop, 2 s, online adaptation: the export's numpy controller in MuJoCo C and its
    JAX policy in MJX (evaluate's sweep) walk the same way, healthy, under a training lock that
    strikes at 0.5 s and under a test lock."""
    seconds = 2.0
    src = sources.load_export_source(exported)
    result = sweep.evaluate_source(
        src, faults.parse_fault_set(lock), seeds=1, episodes=1,
        protocol=agents.Protocol("online"), episode_length=seconds,
    )  # fmt: skip
    mjx = {k: float(v[0, 0]) for k, v in result.per_episode[lock].items()}
    res, c = play.play(exported, lock=lock, seconds=seconds, protocol="online")
    assert mjx["x_distance"] > 0.3 and mjx["fall_rate"] == c["fall_rate"] == 0.0
    assert abs(c["x_distance"] - mjx["x_distance"]) < X_TOLERANCE
    assert abs(c["yaw"] - mjx["yaw"]) < X_TOLERANCE
    np.testing.assert_allclose(res.xy, result.records["xy"][0, 0, 0], atol=X_TOLERANCE)
