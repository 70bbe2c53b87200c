"""``python -m faultquad.play EXPORT``: an exported controller walking in plain MuJoCo (C).

:func:`play` (the CLI :func:`main`: ``--lock``, ``--viewer`` / ``--video``, ``--seconds``, ...)
runs the export's numpy :class:`~faultquad.export.inference.Controller` (for a GrBAL / ReBAL
export, :class:`MPCController`) on :class:`MujocoSim`, the env in the C simulator, and prints the
Table III metrics. Usage and design: docs/architecture.md ("Playing an export in MuJoCo C").
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import importlib.util
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from faultquad.common.cli import ArgumentParser
from faultquad.envs import env as fq_env
from faultquad.envs import faults, robot
from faultquad.eval import metrics
from faultquad.export import inference as inf

VIEWER_LOCK_KEY = ord("9")  # GLFW key of the viewer's "lock now" (the viewer uses every letter)


class PlayError(ValueError):
    """An option or export that play cannot run; the message says why."""


# --------------------------------------------------------------------------- env terms


def measure(
    cfg: fq_env.EnvConfig,
    qpos: jax.Array,
    qvel: jax.Array,
    foot_force: jax.Array,
    power: jax.Array,
    feet_before: jax.Array,
    point_heights: jax.Array,
) -> dict[str, Any]:
    """After a control step: observation, reward and its terms, feet positions, fall flag (as
    ``FaultQuadEnv.step_unchecked`` computes them from its physics state)."""
    foot_contact = (foot_force > cfg.contact_force_threshold).astype(jnp.float32)
    obs = fq_env.observe(qpos, qvel, foot_contact)
    rpy = obs[fq_env.OBS_SLICES["rpy"]]
    feet_after = fq_env.feet_world_positions(qpos)
    q = fq_env.StepQuantities(
        base_vel_world=qvel[0:3],
        rpy=rpy,
        foot_vel_x=(feet_after[:, 0] - feet_before[:, 0]) / cfg.ctrl_dt,
        power=power,
        point_heights=point_heights,
        foot_contact=foot_contact,
        joint_pos=qpos[7:],
    )
    terms = fq_env.reward_terms(cfg, q)
    fallen = fq_env.has_fallen(cfg, qpos[2], rpy)
    return {
        "obs": obs,
        "reward": sum(terms.values()),
        "terms": terms,
        "feet": feet_after,
        "fallen": fallen,
    }


# --------------------------------------------------------------------------- simulator


@dataclasses.dataclass
class SimStep:
    """One control step's outcome (numpy)."""

    obs: np.ndarray  # (37,) float32
    foot_force: np.ndarray  # (4,) N
    reward: float
    terms: dict[str, float]
    fallen: bool
    exploded: bool


class MujocoSim:
    """One robot of :class:`faultquad.envs.env.FaultQuadEnv` in MuJoCo C (float64), with a fault.

    ``fault`` is a :class:`faultquad.envs.faults.Fault`; :meth:`lock_now` adds a lock at run time.
    """

    def __init__(self, env_config: fq_env.EnvConfig, fault: faults.Fault, seed: int = 0) -> None:
        self.env = fq_env.FaultQuadEnv(env_config)
        self.config = env_config
        self.model = copy.deepcopy(self.env.mj_model)
        self.data = mujoco.MjData(self.model)
        self.lock_mask = np.asarray(fault.lock_mask, bool).copy()
        self.lock_angle = np.asarray(fault.lock_angle, np.float64).copy()
        self.onset = np.asarray(fault.onset_s, np.float32).copy()
        self._fault = fault
        self._key = jax.random.PRNGKey(seed)
        m = self.model
        self._floor = m.geom("floor").id
        self._foot_geom = {m.geom(f"{leg}_foot").id: i for i, leg in enumerate(robot.LEG_NAMES)}
        points = [f"torso_corner{i}" for i in range(4)]
        points += [f"{leg}_knee_site" for leg in robot.LEG_NAMES]
        self._points = np.array([m.site(p).id for p in points])
        self._reset = jax.jit(self.env.reset)
        self._pd = jax.jit(self.env.pd_torque)
        self._measure = jax.jit(lambda *a: measure(env_config, *a))
        self._force = np.zeros(6)
        self.time = np.float32(0.0)

    @property
    def n_substeps(self) -> int:
        return self.env.n_substeps

    def active(self, t: np.float32 | None = None) -> np.ndarray:
        """The locks in force at time ``t`` (s; default now), as ``Fault.active``."""
        t = self.time if t is None else t
        return self.lock_mask & (np.float32(t) >= self.onset)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The env's reset state (``env.reset`` with this sim's key, or ``PRNGKey(seed)``) in
        the C data; returns the first observation and the foot forces that go with it."""
        key = self._key if seed is None else jax.random.PRNGKey(seed)
        state = self._reset(key, self._fault)
        d = self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[:] = np.asarray(state.data.qpos, np.float64)
        self.model.eq_data[:, 0] = self.lock_angle
        d.eq_active[:] = self.active(np.float32(0.0))
        mujoco.mj_forward(self.model, d)
        self.time = np.float32(0.0)
        self._feet = np.asarray(state.info["foot_pos"])
        return np.asarray(state.obs), np.asarray(state.info["foot_force_z"])

    def lock_now(self, joint: int) -> None:
        """Lock motor ``joint`` at its current angle from now on."""
        self.lock_mask[joint] = True
        self.lock_angle[joint] = self.data.qpos[7 + joint]
        self.onset[joint] = self.time
        self.model.eq_data[joint, 0] = self.lock_angle[joint]

    def foot_forces(self) -> np.ndarray:
        """(4,) normal force (N) of each foot's floor contact, FL FR HL HR."""
        m, d = self.model, self.data
        out = np.zeros(robot.NUM_LEGS)
        for i in range(d.ncon):
            g1, g2 = (int(g) for g in d.contact.geom[i])
            foot = g2 if g1 == self._floor else g1
            if self._floor in (g1, g2) and foot in self._foot_geom:
                mujoco.mj_contactForce(m, d, i, self._force)
                out[self._foot_geom[foot]] += self._force[0]
        return out

    def step(self, q_des: np.ndarray) -> SimStep:
        """One control step towards the joint targets ``q_des`` (12,) rad."""
        m, d = self.model, self.data
        locked = self.active()
        d.eq_active[:] = locked
        target = np.asarray(q_des, np.float32)
        power = 0.0
        for _ in range(self.n_substeps):
            d.ctrl[:] = np.asarray(self._pd(target, d.qpos[7:], d.qvel[6:], locked))
            mujoco.mj_step(m, d)
            power += float(np.sum(np.abs(d.ctrl * d.qvel[6:])))
        force = self.foot_forces()
        out = self._measure(
            d.qpos.copy(), d.qvel.copy(), force, power / self.n_substeps, self._feet,
            d.site_xpos[self._points, 2].copy(),
        )  # fmt: skip
        self._feet = np.asarray(out["feet"])
        self.time = np.float32(self.time + np.float32(self.config.ctrl_dt))
        obs = np.asarray(out["obs"])
        exploded = not (
            np.all(np.isfinite(d.qpos))
            and np.all(np.isfinite(d.qvel))
            and np.all(np.isfinite(obs))
            and np.all(np.abs(d.qvel[6:]) <= self.config.max_joint_speed)
        )
        return SimStep(
            obs=obs,
            foot_force=force.astype(np.float32),
            reward=float(out["reward"]),
            terms={k: float(v) for k, v in out["terms"].items()},
            fallen=bool(out["fallen"]),
            exploded=exploded,
        )


# --------------------------------------------------------------------------- rollout


@dataclasses.dataclass
class Rollout:
    """A played episode: ``T + 1`` points (the reset first), padded after a fall."""

    xy: np.ndarray  # (T + 1, 2) m
    yaw: np.ndarray  # (T + 1,) rad
    fallen: np.ndarray  # (T + 1,) 1 at the step the robot fell
    qpos: np.ndarray  # (T + 1, nq)
    rewards: np.ndarray  # (steps run,)
    reward_terms: dict[str, np.ndarray]  # weighted terms, each (steps run,)
    steps_run: int
    ctrl_dt: float
    z: np.ndarray | None

    def metrics(self, v_d: float) -> dict[str, float]:
        """The Table III criteria (and ours) of this episode, :func:`metrics.episode_metrics`."""
        duration = (len(self.xy) - 1) * self.ctrl_dt
        out = metrics.episode_metrics(self.xy, self.yaw, self.fallen, v_d=v_d, duration=duration)
        return {k: float(v) for k, v in out.items()}


def _yaw(obs: np.ndarray) -> float:
    return float(obs[fq_env.OBS_SLICES["rpy"]][2])


def rollout(
    controller: inf.Controller,
    sim: MujocoSim,
    seconds: float,
    before_step: Callable[[], bool] | None = None,
    seed: int | None = None,
    keep_latent: bool = False,
) -> Rollout:
    """Run ``controller`` on ``sim`` for ``seconds`` from a reset (until a fall).

    ``before_step()`` is called before every control step (the viewer's pacing and key
    handling); returning False stops the episode there. ``seed``: the reset's key (default the
    sim's); ``keep_latent``: the controller keeps the z its previous episode inferred
    (:meth:`faultquad.export.inference.Controller.reset`).
    """
    n = int(round(seconds / sim.config.ctrl_dt))
    if n < 1:
        raise PlayError(f"--seconds {seconds} is shorter than one control step")
    obs, force = sim.reset(seed)
    controller.reset(sim.active(), keep_latent=keep_latent)
    lock = sim.active()
    d = sim.data
    xy, yaw, fallen, qpos = [d.qpos[:2].copy()], [_yaw(obs)], [0.0], [d.qpos.copy()]
    rewards: list[float] = []
    terms: list[dict[str, float]] = []
    reward: float | None = None
    for _ in range(n):
        if before_step is not None and not before_step():
            break
        now = sim.active()
        if not np.array_equal(now, lock):
            controller.set_lock_hint(now)
            lock = now
        q_des = controller.step(obs, force, reward)
        before = (d.qpos.copy(), d.qvel.copy())
        out = sim.step(q_des)
        if out.exploded:  # as evaluate: a fall, the state before it kept
            d.qpos[:], d.qvel[:] = before
            fallen.append(1.0)
            break
        obs, force, reward = out.obs, out.foot_force, out.reward
        rewards.append(reward)
        terms.append(out.terms)
        xy.append(d.qpos[:2].copy())
        yaw.append(_yaw(obs))
        fallen.append(float(out.fallen))
        qpos.append(d.qpos.copy())
        if out.fallen:
            break

    def padded(points: list[Any], fill: Any = None) -> np.ndarray:  # frozen after the end
        return np.asarray(points + [points[-1] if fill is None else fill] * (n + 1 - len(points)))

    return Rollout(
        xy=padded(xy),
        yaw=padded(yaw),
        fallen=padded(fallen, 0.0),
        qpos=padded(qpos),
        rewards=np.asarray(rewards),
        reward_terms={k: np.asarray([t[k] for t in terms]) for k in (terms[0] if terms else {})},
        steps_run=len(fallen) - 1,
        ctrl_dt=sim.config.ctrl_dt,
        z=None if controller.z is None else np.asarray(controller.z),
    )


# --------------------------------------------------------------------------- play


class MPCController:
    """A GrBAL / ReBAL dynamics-model export as play's controller, with the step interface of
    :class:`faultquad.export.inference.Controller`: before every step the model adapts online to the
    episode's own transitions (GrBAL's inner step on its last M, ReBAL's recurrent memory) and
    a sampling MPC plans the action on it (JAX,
    :func:`faultquad.agents.mb.controller.array_hooks`, as :func:`faultquad.eval.agents.mb_agent`
    runs it); the action mode maps it to joint targets (residual mode adds the numpy trot
    generator's). No exploration phase; ``reward`` is not needed."""

    def __init__(self, export_dir: str | os.PathLike[str], seed: int = 0) -> None:
        from faultquad.agents.mb.controller import array_hooks
        from faultquad.envs import actions, gaitcore
        from faultquad.eval.sources import load_mb_export_source

        src = load_mb_export_source(export_dir)
        cfg = src.env_config
        self.env_config = cfg
        self.ctrl_dt = float(cfg.ctrl_dt)
        self.kp = np.tile(np.asarray(cfg.pd_kp, np.float64), robot.NUM_LEGS)
        self.kd = np.tile(np.asarray(cfg.pd_kd, np.float64), robot.NUM_LEGS)
        self.joint_names = robot.JOINT_NAMES
        params = jax.tree.map(lambda x: x[0], src.params)  # the one model
        init, act, observe = array_hooks(src.agent.controller)
        self._carry0 = init()
        self._act = jax.jit(functools.partial(act, params))
        self._observe = jax.jit(functools.partial(observe, params))
        self._targets = jax.jit(lambda a, q_ref: actions.joint_targets(a, q_ref, cfg.action))
        self._residual = cfg.action.mode == "residual"
        self.generator = gaitcore.ReferenceGenerator(cfg.gait)
        self.z = None
        self._seed = seed
        self.reset()

    def reset(self, lock_hint: Any = None, keep_latent: bool = False) -> None:
        """A new episode: empty model memory (the meta-trained prior), step 0."""
        if keep_latent:
            raise ValueError("a GrBAL/ReBAL controller adapts online; it keeps no latent")
        self._lock = inf.lock_mask(lock_hint, robot.JOINT_NAMES)
        self.generator.reset(self._lock)
        self._carry = self._carry0
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._keys = jax.random.PRNGKey(self._seed)
        self.steps = 0
        self.time = np.float32(0.0)

    def set_lock_hint(self, lock_hint: Any) -> None:
        self._lock = inf.lock_mask(lock_hint, robot.JOINT_NAMES)

    def step(self, obs: np.ndarray, foot_force: np.ndarray, reward: float | None = None) -> Any:
        """Joint targets (12,) rad for this control step (``reward`` is ignored)."""
        del reward
        o = jnp.asarray(obs, jnp.float32)
        if self._prev is not None:  # the transition that led here
            self._carry = self._observe(self._carry, *self._prev, o, jnp.bool_(True))
        self._keys, key = jax.random.split(self._keys)
        action = self._act(self._carry, o, key)
        q_ref = np.zeros(robot.NUM_JOINTS, np.float32)
        if self._residual:
            force = np.asarray(foot_force, np.float32)
            yaw = float(obs[fq_env.OBS_SLICES["rpy"]][2])
            q_ref = self.generator.step(self.time, force, self._lock, yaw)
        self._prev = (o, action)
        self.steps += 1
        self.time = np.float32(self.time + np.float32(self.ctrl_dt))
        return np.asarray(self._targets(action, jnp.asarray(q_ref)))


def load(
    export: str | os.PathLike[str],
    protocol: str = "explore",
    explore_steps: int = 50,
    online_context: int | None = None,
) -> tuple[inf.Controller | MPCController, fq_env.EnvConfig]:
    """The export's controller (numpy :class:`~faultquad.export.inference.Controller`, or
    :class:`MPCController` for a GrBAL/ReBAL export) and the env config it was trained in (as
    :mod:`faultquad.eval.sources` reads it); PlayError for what play cannot run."""
    from faultquad.eval.agents import EvaluationError
    from faultquad.eval.sources import load_export_source

    d = inf.resolve_export_dir(export)
    manifest = json.loads((d / inf.MANIFEST_NAME).read_text(encoding="utf-8"))
    if manifest.get("format") == inf.MB_FORMAT_NAME:
        if protocol != "explore" or explore_steps != 50 or online_context is not None:
            raise PlayError(
                f"{d}: a GrBAL/ReBAL controller adapts online by design; --protocol, "
                "--explore-steps and --online-context do not apply to it"
            )
        try:
            mpc = MPCController(d)
        except EvaluationError as e:
            raise PlayError(str(e)) from e
        return mpc, mpc.env_config
    try:
        controller = inf.Controller.load(d, protocol, explore_steps, online_context)
    except ValueError as e:  # ExportFormatError, bad protocol options
        raise PlayError(str(e)) from e
    cfg = load_export_source(d).env_config
    kp = np.tile(cfg.pd_kp, robot.NUM_LEGS)
    if controller.ctrl_dt != cfg.ctrl_dt or not np.allclose(controller.kp, kp):
        raise PlayError(f"{d}: the controller's ctrl_dt / PD gains differ from its env config's")
    return controller, cfg


class _ViewerHooks:
    """``before_step`` for the passive viewer: real-time pacing, the lock key, window close.

    ``on_key`` runs in the viewer's thread and only sets a flag; the lock is applied between
    control steps, in the simulating thread.
    """

    def __init__(self, sim: MujocoSim, key_joint: int) -> None:
        self.sim, self.key_joint = sim, key_joint
        self.handle: Any = None
        self.pending = False
        self._next: float | None = None

    def on_key(self, keycode: int) -> None:
        if keycode == VIEWER_LOCK_KEY:
            self.pending = True

    def __call__(self) -> bool:
        self.handle.sync()
        now = time.perf_counter()
        self._next = now if self._next is None else self._next + self.sim.config.ctrl_dt
        time.sleep(max(0.0, self._next - now))
        if self.pending and not self.sim.lock_mask[self.key_joint]:
            self.sim.lock_now(self.key_joint)
            name = robot.JOINT_NAMES[self.key_joint]
            print(f"t = {self.sim.time:.2f} s: {name} locked", flush=True)
        self.pending = False
        return bool(self.handle.is_running())


def _check_display() -> None:
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise PlayError("--viewer needs a display (DISPLAY is not set); use --video PATH instead")


def _run_viewer(controller: inf.Controller, sim: MujocoSim, seconds: float, key: str) -> Rollout:
    import mujoco.viewer

    hooks = _ViewerHooks(sim, robot.JOINT_NAMES.index(key))
    with mujoco.viewer.launch_passive(sim.model, sim.data, key_callback=hooks.on_key) as handle:
        hooks.handle = handle
        print(f"viewer: press 9 to lock {key} at its current angle", flush=True)
        return rollout(controller, sim, seconds, hooks)


def _check_video(path: Path) -> None:
    from faultquad.eval import figures

    try:
        figures.gl_backend()
    except RuntimeError as e:
        raise PlayError(f"--video needs off-screen rendering: {e}") from e
    if importlib.util.find_spec("imageio") is None:
        raise PlayError("--video needs imageio: pip install imageio imageio-ffmpeg")
    if path.suffix.lower() != ".mp4":
        raise PlayError(f"--video {path}: give an .mp4 path")


def parse_lock(spec: str) -> faults.Fault:
    """The one fault of a ``--lock`` spec (``none``, ``MOTOR[@ANGLE][:ONSET]``, '+'-joined);
    PlayError naming what is allowed otherwise."""
    if "," in spec or (spec.strip() in faults.NAMED_SETS and spec.strip() != faults.HEALTHY):
        raise PlayError(
            f"--lock {spec!r}: play runs one fault (a motor spec such as HR_knee, HR_knee@1.2:2.5 "
            "or FL_hip+HR_knee, or none), not a set or a list of faults"
        )
    try:
        return faults.parse_fault(spec)[1]
    except faults.FaultSpecError as e:
        raise PlayError(f"--lock: {e}") from e


def format_metrics(values: dict[str, float]) -> str:
    """The Table III criteria (and the fall) as aligned text lines."""
    rows = [(metrics.CRITERION_LABELS[c], f"{values[c]:.3f}") for c in metrics.TABLE3_CRITERIA]
    rows.append(("fell", "yes" if values["fall_rate"] > 0 else "no"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"  {label:<{width}}  {value}" for label, value in rows)


def play(
    export: str | os.PathLike[str],
    lock: str = "none",
    seconds: float = 10.0,
    protocol: str = "explore",
    explore_steps: int = 50,
    online_context: int | None = None,
    seed: int = 0,
    viewer: bool = False,
    video: str | os.PathLike[str] | None = None,
    key_lock: str = "HR_knee",
) -> tuple[Rollout, dict[str, float]]:
    """Play an export under the fault ``lock`` (faults.py spec) for ``seconds``: the rollout
    and its metrics. Raises PlayError (or FileNotFoundError for a missing export)."""
    if viewer and video is not None:
        raise PlayError("give --viewer or --video, not both")
    if key_lock not in robot.JOINT_NAMES:
        raise PlayError(f"--key-lock {key_lock!r} is not a motor ({', '.join(robot.JOINT_NAMES)})")
    fault = parse_lock(lock)
    if viewer:
        _check_display()
    if video is not None:
        _check_video(Path(video))
    controller, cfg = load(export, protocol, explore_steps, online_context)
    sim = MujocoSim(cfg, fault, seed)
    if viewer:
        result = _run_viewer(controller, sim, seconds, key_lock)
    else:
        result = rollout(controller, sim, seconds)
    if video is not None:
        from faultquad.eval import figures

        if figures.render_video(sim.model, result.qpos, video, fps=1.0 / cfg.ctrl_dt) is None:
            raise PlayError(f"--video {video} could not be written (pip install imageio-ffmpeg)")
    return result, result.metrics(cfg.target_velocity)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = ArgumentParser(
        prog="python -m faultquad.play",
        description="Run an exported controller (numpy) in plain MuJoCo and print the Table "
        "III metrics of the rollout.",
        allow_abbrev=False,
    )
    p.add_argument("export", help="policy export directory (python -m faultquad.export)")
    p.add_argument(
        "--lock", default="none", help="fault: MOTOR[@ANGLE][:ONSET], '+'-joined, or none"
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--viewer", action="store_true", help="MuJoCo's passive viewer, real time")
    out.add_argument("--video", default=None, metavar="PATH", help="render an MP4 headless")
    p.add_argument("--seconds", type=float, default=10.0, help="episode length (s)")
    p.add_argument("--protocol", choices=inf.PROTOCOLS, default="explore")
    p.add_argument("--explore-steps", type=int, default=50, help="exploration control steps")
    p.add_argument(
        "--online-context", type=int, default=None, help="online buffer (default: training's)"
    )
    p.add_argument("--seed", type=int, default=0, help="rng seed of the reset's joint noise")
    p.add_argument("--key-lock", default="HR_knee", help="motor the viewer's 9 key locks")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; exit 2 with ``error: ...`` on a bad export, option or fault spec."""
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        result, values = play(
            args.export, lock=args.lock, seconds=args.seconds, protocol=args.protocol,
            explore_steps=args.explore_steps, online_context=args.online_context,
            seed=args.seed, viewer=args.viewer, video=args.video, key_lock=args.key_lock,
        )  # fmt: skip
    except (PlayError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ran = result.steps_run * result.ctrl_dt
    print(
        f"{args.export}: lock {args.lock}, protocol {args.protocol}, {ran:.2f} of "
        f"{args.seconds:g} s in plain MuJoCo"
    )
    print(format_metrics(values))
    if result.z is not None:
        print(f"  z (last step)  {np.array2string(result.z, precision=3)}")
    if args.video:
        print(f"video: {args.video}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
