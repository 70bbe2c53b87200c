"""The MJX quadruped environment with per-environment motor locks (docs/method.md §1-3).

:class:`FaultQuadEnv` (:func:`make_env`): pure ``reset(rng, fault, task_id) -> State`` and
``step(state, action) -> State`` of one environment (``jax.vmap`` them); :class:`VecEnv`: a
batch with auto-reset and a fault distribution; :func:`reward_terms` and :func:`observe`: the
reward table and the observation. Design: docs/architecture.md ("Env and reward terms"); the
reward's forms and weights: docs/training.md ("Reward").
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import support as mjx_support

from faultquad.common import fields
from faultquad.envs import actions, gait, robot
from faultquad.envs.faults import Fault, FaultSet
from faultquad.envs.layout import OBS_SIZE, OBS_SLICES

ACTION_SIZE = robot.NUM_JOINTS
REWARD_TERMS: tuple[str, ...] = (
    "velocity_tracking",
    "forward_velocity",
    "roll_pitch",
    "foot_forward",
    "foot_direction",
    "motor_cost",
    "body_contact",
    "foot_contact",
    "heading",
    "overspeed",
    "pose",
    "heading_abs",
)
#: The terms a function of the observation alone (:func:`reward_from_obs`).
OBS_REWARD_TERMS: tuple[str, ...] = tuple(
    t for t in REWARD_TERMS if t not in ("foot_forward", "foot_direction", "motor_cost",
                                         "body_contact")
)  # fmt: skip


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward terms (docs/training.md, "Reward"): the paper's six (§III-A),
    terms (1) and (3) each in two forms (the default forms do not pay for running faster than
    v_d), and ``heading``, ``overspeed``, ``pose`` and ``heading_abs`` (ours); each term's unit
    is in its docstring. A field added after runs were stored carries the weight those runs had
    in its ``stored_default`` metadata."""

    velocity_tracking: float = field(
        default=1.0,
        metadata={
            "help": "term (1), tracking form: weight of exp(-((v_x - v_d)^2 + v_y^2) / "
            "tracking_sigma^2), world frame",
            fields.STORED_DEFAULT: 0.0,  # runs written before the tracking form existed
        },
    )
    forward_velocity: float = field(
        default=0.0,
        metadata={"help": "term (1), capped form: weight of (min(v_x, v_d) - |v_y|) / v_d"},
    )
    roll_pitch: float = field(
        default=1.0, metadata={"help": "weight of -(roll^2 + pitch^2), rad^2"}
    )
    foot_forward: float = field(
        default=0.1,
        metadata={
            "help": "term (3), capped at v_d: weight of the mean over feet of "
            "clip(v_foot_x / v_d, -1, 1)",
            fields.STORED_DEFAULT: 0.0,
        },
    )
    foot_direction: float = field(
        default=0.0,
        metadata={"help": "term (3), first form: mean of clip(v_foot_x / v_d, -2, 2)"},
    )
    motor_cost: float = field(
        default=0.001, metadata={"help": "weight of -sum |tau * qd| (mechanical power, W)"}
    )
    body_contact: float = field(
        default=0.5, metadata={"help": "weight of -(number of torso/knee points on the ground)"}
    )
    foot_contact: float = field(
        default=0.1, metadata={"help": "weight of the fraction of feet in contact"}
    )
    heading: float = field(
        default=1.0,  # tuned: cuts mean |yaw| on every lock (docs/training.md)
        metadata={
            "help": "weight of -yaw^2 (rad^2), yaw from the commanded heading +x (ours)",
            fields.STORED_DEFAULT: 0.0,  # runs and exports written before the term existed
        },
    )
    overspeed: float = field(
        default=0.0,
        metadata={"help": "weight of -(max(v_x - v_d, 0) / v_d)^2, world frame (ours)"},
    )
    pose: float = field(
        default=0.3,  # tuned: removes the hind-hip falls (docs/training.md, Reward, "pose")
        metadata={
            "help": "weight of -sum_j (q_j - J_init_j)^2 (rad^2): the walking posture's "
            "distance from the standing pose, where the locks sit (ours)",
            fields.STORED_DEFAULT: 0.0,  # runs and exports written before the term existed
        },
    )
    heading_abs: float = field(
        default=0.5,  # tuned: removes the steady nose offsets of a few degrees (docs/training.md)
        metadata={
            "help": "weight of -|yaw| (rad), yaw from the commanded heading +x (ours): unlike "
            "the quadratic heading term its pull does not fade near yaw 0",
            fields.STORED_DEFAULT: 0.0,  # runs and exports written before the term existed
        },
    )


@dataclass(frozen=True)
class EnvConfig:
    """Environment settings. Times in s, lengths in m, angles in rad."""

    ctrl_dt: float = field(
        default=0.02, metadata={"help": "control period (s), a multiple of the physics dt"}
    )
    episode_length_s: float = field(
        default=5.0, metadata={"help": "truncation time of an episode (s)"}
    )
    target_velocity: float = field(
        default=0.5, metadata={"help": "commanded forward speed v_d (m/s)"}
    )
    tracking_sigma: float = field(
        default=0.25, metadata={"help": "width (m/s) of the velocity_tracking kernel"}
    )
    fall_height: float = field(
        default=0.14, metadata={"help": "torso height (m) below which the robot has fallen"}
    )
    fall_tilt: float = field(
        default=0.8, metadata={"help": "|roll| or |pitch| (rad) above which the robot has fallen"}
    )
    init_joint_noise: float = field(
        default=0.05, metadata={"help": "uniform noise (rad) on the initial joint angles"}
    )
    init_yaw_noise: float = field(
        default=0.0,
        metadata={
            "help": "uniform noise (rad) on the initial heading, for training: the policy "
            "must turn back to +x; evaluation sweeps start facing +x (ours)"
        },
    )
    yaw_torque_max: float = field(
        default=0.0,
        metadata={
            "help": "a constant yaw torque (N·m, about the world z axis) on the torso, drawn per "
            "episode uniformly in [-max, max], for training: a persistent turning disturbance "
            "on any leg set; evaluation sweeps run without it (ours)"
        },
    )
    lateral_force_max: float = field(
        default=0.0,
        metadata={
            "help": "a constant force (N, along the world y axis) at the torso's CoM, drawn per "
            "episode uniformly in [-max, max], for training: a persistent sideways push on any "
            "leg set; evaluation sweeps run without it (ours)"
        },
    )
    contact_force_threshold: float = field(
        default=5.0, metadata={"help": "vertical foot force (N) above which a foot is in contact"}
    )
    body_contact_height: float = field(
        default=0.03,
        metadata={
            "help": "height (m) under which a torso corner or knee counts as touching the ground"
        },
    )
    pd_kp: tuple[float, float, float] = field(
        default=tuple(robot.PD_KP[:3]),
        metadata={"help": "PD stiffness (N·m/rad) for (abd, hip, knee)"},
    )
    pd_kd: tuple[float, float, float] = field(
        default=tuple(robot.PD_KD[:3]),
        metadata={"help": "PD damping (N·m·s/rad) for (abd, hip, knee)"},
    )
    max_joint_speed: float = field(
        default=100.0, metadata={"help": "|qd| (rad/s) beyond which the state counts as exploded"}
    )
    action: actions.ActionConfig = field(default_factory=actions.ActionConfig)
    gait: gait.GaitConfig = field(default_factory=gait.GaitConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        positive = (
            "ctrl_dt", "episode_length_s", "target_velocity", "tracking_sigma", "fall_height",
            "fall_tilt",
        )  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"EnvConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("init_joint_noise", "init_yaw_noise"):
            if not 0 <= getattr(self, name) <= math.pi:
                raise ValueError(
                    f"EnvConfig.{name} must be in [0, pi] rad, got {getattr(self, name)}"
                )
        if not 0 <= self.yaw_torque_max < math.inf:
            raise ValueError(
                f"EnvConfig.yaw_torque_max must be a finite torque >= 0 N·m, got "
                f"{self.yaw_torque_max}"
            )
        if not 0 <= self.lateral_force_max < math.inf:
            raise ValueError(
                f"EnvConfig.lateral_force_max must be a finite force >= 0 N, got "
                f"{self.lateral_force_max}"
            )

    def for_evaluation(self) -> EnvConfig:
        """This config without its training-only perturbations (``init_yaw_noise``,
        ``yaw_torque_max``, ``lateral_force_max``): what every evaluation runs, as Table III's
        episodes do."""
        return dataclasses.replace(
            self, init_yaw_noise=0.0, yaw_torque_max=0.0, lateral_force_max=0.0
        )


@struct.dataclass
class State:
    """One environment's state (or a batch of them, with a leading axis)."""

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


# --------------------------------------------------------------------------- small math


def quat_to_rpy(quat: jax.Array) -> jax.Array:
    """(w, x, y, z) unit quaternion -> roll, pitch, yaw (rad), ZYX convention."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw])


def quat_to_mat(quat: jax.Array) -> jax.Array:
    """(w, x, y, z) unit quaternion -> 3x3 rotation matrix (body -> world)."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b of (w, x, y, z) quaternions: the rotation b, then a."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])  # fmt: skip


# --------------------------------------------------------------------------- reward terms


def reward_velocity_tracking(
    base_vel_world: jax.Array, target_velocity: float, sigma: float
) -> jax.Array:
    """Term (1), tracking form: exp(-((v_x - v_d)^2 + v_y^2) / sigma^2), in (0, 1]. Its mean
    over a stride peaks where the mean speed is v_d: running faster than commanded earns less."""
    err2 = (base_vel_world[0] - target_velocity) ** 2 + base_vel_world[1] ** 2
    return jnp.exp(-err2 / sigma**2)


def reward_forward_velocity(base_vel_world: jax.Array, target_velocity: float) -> jax.Array:
    """Term (1), capped form: velocity along +x capped at v_d, minus lateral speed, over v_d.
    With the speed oscillating inside a stride its mean keeps rising above v_d."""
    vx, vy = base_vel_world[0], base_vel_world[1]
    return (jnp.minimum(vx, target_velocity) - jnp.abs(vy)) / target_velocity


def reward_roll_pitch(rpy: jax.Array) -> jax.Array:
    """Term (2): -(roll^2 + pitch^2), rad^2."""
    return -(rpy[0] ** 2 + rpy[1] ** 2)


def reward_foot_forward(foot_vel_x: jax.Array, target_velocity: float) -> jax.Array:
    """Term (3): mean over the 4 feet of the forward foot velocity (world x) in units of v_d,
    clipped to [-1, 1]: a foot faster than v_d earns no more."""
    return jnp.mean(jnp.clip(foot_vel_x / target_velocity, -1.0, 1.0))


def reward_foot_direction(foot_vel_x: jax.Array, target_velocity: float) -> jax.Array:
    """Term (3), first form: as :func:`reward_foot_forward` but clipped to [-2, 2]."""
    return jnp.mean(jnp.clip(foot_vel_x / target_velocity, -2.0, 2.0))


def reward_motor_cost(power_w: jax.Array) -> jax.Array:
    """Term (4): -sum_j |tau_j qd_j| (W), averaged over the physics steps of a control step."""
    return -power_w


def reward_body_contact(point_heights: jax.Array, threshold: float) -> jax.Array:
    """Term (5): -(number of torso corners and knees below ``threshold`` m)."""
    return -jnp.sum(point_heights < threshold).astype(jnp.float32)


def reward_foot_contact(foot_contact: jax.Array) -> jax.Array:
    """Term (6): fraction of the 4 feet in contact with the ground."""
    return jnp.mean(foot_contact)


def _wrap_angle(angle: jax.Array) -> jax.Array:
    """An angle (rad) wrapped to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def reward_heading(yaw: jax.Array) -> jax.Array:
    """Ours (not in the paper): -(yaw wrapped to (-pi, pi])^2, rad^2; commanded heading +x."""
    return -(_wrap_angle(yaw) ** 2)


def reward_heading_abs(yaw: jax.Array) -> jax.Array:
    """Ours (not in the paper): -|yaw wrapped to (-pi, pi]|, rad; commanded heading +x. Its
    gradient keeps its size near yaw 0, where the quadratic :func:`reward_heading` pays almost
    nothing for a steady offset of a few degrees."""
    return -jnp.abs(_wrap_angle(yaw))


def reward_pose(joint_pos: jax.Array) -> jax.Array:
    """Ours (not in the paper): -sum_j (q_j - J_init_j)^2 over the 12 joints, rad^2. The locks
    hold a joint at the standing pose J_init; a policy whose walking posture is far from it
    meets a lock it never saw (docs/training.md, Reward, "pose")."""
    return -jnp.sum((joint_pos - jnp.asarray(robot.J_INIT, joint_pos.dtype)) ** 2)


def reward_overspeed(base_vel_world: jax.Array, target_velocity: float) -> jax.Array:
    """Ours (not in the paper, weight 0 by default): -(max(v_x - v_d, 0) / v_d)^2, a penalty on
    running faster than commanded (the capped form of term (1) alone does not stop it)."""
    return -((jnp.maximum(base_vel_world[0] - target_velocity, 0.0) / target_velocity) ** 2)


def reward_from_obs(obs: jax.Array, next_obs: jax.Array, cfg: EnvConfig) -> jax.Array:
    """The part of the reward that is a function of the observation alone (for MPC baselines).

    The terms of :data:`OBS_REWARD_TERMS` of :func:`reward_terms`, with the env's weights; the
    world-frame velocity is the base-frame velocity turned by yaw (roll and pitch ignored).
    The other terms need simulator state that the observation does not hold and are left out.
    """
    del obs
    v_b = next_obs[OBS_SLICES["base_lin_vel"]]
    rpy = next_obs[OBS_SLICES["rpy"]]
    c, s = jnp.cos(rpy[2]), jnp.sin(rpy[2])
    v_w = jnp.array([c * v_b[0] - s * v_b[1], s * v_b[0] + c * v_b[1], 0.0])
    q = StepQuantities(  # feet velocities, power and body points are not observed: placeholders
        base_vel_world=v_w,
        rpy=rpy,
        foot_vel_x=jnp.zeros(4),
        power=jnp.zeros(()),
        point_heights=jnp.ones(8),
        foot_contact=next_obs[OBS_SLICES["foot_contact"]],
        joint_pos=next_obs[OBS_SLICES["joint_pos"]],
    )
    terms = reward_terms(cfg, q)
    return sum(terms[k] for k in OBS_REWARD_TERMS)


@struct.dataclass
class StepQuantities:
    """What the reward terms read after a control step."""

    base_vel_world: jax.Array  # (3,) m/s, free joint qvel[0:3]
    rpy: jax.Array  # (3,) rad
    foot_vel_x: jax.Array  # (4,) m/s, world x, over the control step
    power: jax.Array  # () W, mean over the physics steps of sum |tau qd|
    point_heights: jax.Array  # (8,) m, torso corners and knees
    foot_contact: jax.Array  # (4,) 0/1
    joint_pos: jax.Array  # (12,) rad


def reward_terms(cfg: EnvConfig, q: StepQuantities) -> dict[str, jax.Array]:
    """The weighted reward terms ``{term: value}`` (in :data:`REWARD_TERMS` order); they sum
    to the reward. The one place where each term meets its weight."""
    w, v_d = cfg.reward, cfg.target_velocity
    unweighted = {
        "velocity_tracking": reward_velocity_tracking(q.base_vel_world, v_d, cfg.tracking_sigma),
        "forward_velocity": reward_forward_velocity(q.base_vel_world, v_d),
        "roll_pitch": reward_roll_pitch(q.rpy),
        "foot_forward": reward_foot_forward(q.foot_vel_x, v_d),
        "foot_direction": reward_foot_direction(q.foot_vel_x, v_d),
        "motor_cost": reward_motor_cost(q.power),
        "body_contact": reward_body_contact(q.point_heights, cfg.body_contact_height),
        "foot_contact": reward_foot_contact(q.foot_contact),
        "heading": reward_heading(q.rpy[2]),
        "overspeed": reward_overspeed(q.base_vel_world, v_d),
        "pose": reward_pose(q.joint_pos),
        "heading_abs": reward_heading_abs(q.rpy[2]),
    }
    return {k: getattr(w, k) * unweighted[k] for k in REWARD_TERMS}


def observe(qpos: jax.Array, qvel: jax.Array, foot_contact: jax.Array) -> jax.Array:
    """The (37,) float32 observation (:data:`OBS_SLICES`) of a full qpos (19,), qvel (18,)
    and the foot contacts (4,)."""
    quat = qpos[3:7]
    obs = jnp.concatenate(
        [
            quat_to_mat(quat).T @ qvel[0:3],
            quat_to_rpy(quat),
            qvel[3:6],
            qpos[7:],
            qvel[6:],
            foot_contact,
        ]
    )
    return obs.astype(jnp.float32)


def has_fallen(cfg: EnvConfig, base_height: jax.Array, rpy: jax.Array) -> jax.Array:
    """The fall test: torso below ``fall_height``, or roll or pitch beyond ``fall_tilt`` (rad)."""
    return (
        (base_height < cfg.fall_height)
        | (jnp.abs(rpy[0]) > cfg.fall_tilt)
        | (jnp.abs(rpy[1]) > cfg.fall_tilt)
    )


# --------------------------------------------------------------------------- the env


class FaultQuadEnv:
    """Lite3-class quadruped on flat ground, walking forward at ``v_d`` with motor locks."""

    observation_size = OBS_SIZE
    action_size = ACTION_SIZE

    def __init__(self, config: EnvConfig | None = None, scene: str = "scene.xml") -> None:
        self.config = config or EnvConfig()
        self.mj_model = robot.load_model(scene)
        physics_dt = float(self.mj_model.opt.timestep)
        n = self.config.ctrl_dt / physics_dt
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(
                f"EnvConfig.ctrl_dt={self.config.ctrl_dt} s must be a positive multiple of the "
                f"physics dt {physics_dt} s"
            )
        self.n_substeps = int(round(n))
        self.episode_steps = int(round(self.config.episode_length_s / self.config.ctrl_dt))
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        self._check_model()
        home = mujoco.MjData(self.mj_model)
        mujoco.mj_resetDataKeyframe(self.mj_model, home, self.mj_model.key("home").id)
        mujoco.mj_forward(self.mj_model, home)
        self._home_data = mjx.put_data(self.mj_model, home, impl="jax")
        self._home_qpos = jnp.asarray(home.qpos, jnp.float32)
        m = self.mj_model
        points = [f"torso_corner{i}" for i in range(4)] + [
            f"{leg}_knee_site" for leg in robot.LEG_NAMES
        ]
        self._body_point_ids = np.array([m.site(p).id for p in points])
        self._torso_body_id = int(m.jnt_bodyid[0])  # the body of the free joint
        self._kp = jnp.asarray(np.tile(self.config.pd_kp, robot.NUM_LEGS), jnp.float32)
        self._kd = jnp.asarray(np.tile(self.config.pd_kd, robot.NUM_LEGS), jnp.float32)
        self._tau_max = jnp.asarray(robot.TORQUE_LIMIT, jnp.float32)
        self._speed_max = jnp.asarray(robot.SPEED_LIMIT, jnp.float32)

    def _check_model(self) -> None:
        m = self.mj_model
        names = [m.joint(i).name for i in range(1, m.njnt)]
        if tuple(names) != robot.JOINT_NAMES:
            raise ValueError(f"MJCF joint order {names} differs from robot.JOINT_NAMES")
        eq_joints = [m.joint(int(m.eq_obj1id[i])).name for i in range(m.neq)]
        if tuple(eq_joints) != robot.JOINT_NAMES:
            raise ValueError(f"MJCF lock equalities {eq_joints} differ from robot.JOINT_NAMES")
        pairs = [
            m.geom(int(g1)).name if m.geom(int(g2)).name == "floor" else m.geom(int(g2)).name
            for g1, g2 in zip(m.pair_geom1, m.pair_geom2, strict=True)
        ]
        if pairs != [f"{leg}_foot" for leg in robot.LEG_NAMES]:
            raise ValueError(f"MJCF contact pairs {pairs} must be the four feet in leg order")

    # -- physics helpers ------------------------------------------------------------------
    def model_for(self, fault: Fault) -> mjx.Model:
        """The MJX model with this fault's lock angles (eq_data[:, 0], relative to qpos0 = 0)."""
        eq_data = self.mjx_model.eq_data.at[:, 0].set(fault.lock_angle)
        return self.mjx_model.replace(eq_data=eq_data)

    def with_torso_push(
        self,
        data: mjx.Data,
        yaw_torque: jax.Array | float = 0.0,
        lateral_force: jax.Array | float = 0.0,
    ) -> mjx.Data:
        """``data`` with a torque (N·m) about the world z axis on the torso (positive turns the
        nose left) and a force (N) along the world y axis at its CoM (positive pushes it to the
        left) as its only applied forces. ``xfrc_applied`` rows are (force, torque) in the
        world frame at the body's CoM; a state field of mjx.Data, so the push holds for the
        whole episode."""
        xfrc = jnp.zeros_like(data.xfrc_applied)
        xfrc = xfrc.at[self._torso_body_id, 1].set(lateral_force)
        return data.replace(xfrc_applied=xfrc.at[self._torso_body_id, 5].set(yaw_torque))

    def foot_force_z(self, data: mjx.Data) -> jax.Array:
        """Normal force (N) of each foot's floor contact (the floor is horizontal)."""
        return jnp.stack(
            [mjx_support.contact_force(self.mjx_model, data, i)[0] for i in range(robot.NUM_LEGS)]
        )

    def pd_torque(
        self, q_target: jax.Array, q: jax.Array, qd: jax.Array, locked: jax.Array
    ) -> jax.Array:
        """Our PD law with torque and speed limits; a locked motor gives no torque (N·m)."""
        tau = jnp.clip(self._kp * (q_target - q) - self._kd * qd, -self._tau_max, self._tau_max)
        over_speed = (jnp.abs(qd) > self._speed_max) & (tau * qd > 0)
        return jnp.where(locked | over_speed, 0.0, tau)

    def physics(self, model: mjx.Model, data: mjx.Data, q_target: jax.Array, locked: jax.Array):
        """Run the physics steps of one control step; returns (data, mean mechanical power W)."""

        def substep(d, _):
            tau = self.pd_torque(q_target, d.qpos[7:], d.qvel[6:], locked)
            d = mjx.step(model, d.replace(ctrl=tau))
            return d, jnp.sum(jnp.abs(tau * d.qvel[6:]))

        data, power = jax.lax.scan(substep, data, None, length=self.n_substeps)
        return data, jnp.mean(power)

    # -- reset / step ---------------------------------------------------------------------
    def reset(
        self,
        rng: jax.Array,
        fault: Fault,
        task_id: jax.Array | int = -1,
        kinematics: bool = True,
        push_scale: jax.Array | float = 1.0,
    ) -> State:
        """A fresh episode in the standing pose (with small joint noise) under ``fault``.

        ``push_scale`` in [0, 1] scales the episode's training pushes, its yaw torque (drawn in
        ``[-yaw_torque_max, yaw_torque_max]``) and its lateral force (in
        ``[-lateral_force_max, lateral_force_max]``; no effect where those are 0): a trainer's
        schedule.

        ``kinematics=False`` skips ``mjx.kinematics``: only the state fields of ``data``
        (:data:`DATA_STATE_FIELDS`) are then those of the new pose, the derived ones (``xpos``,
        ``site_xpos``, ...) still the home pose's until the first ``step`` recomputes them. The
        observation and ``info`` are the same either way (the auto-reset of :class:`VecEnv`
        uses it: it is ~8 % of a control step's FLOPs, for fields nothing reads)."""
        rng, noise_rng = jax.random.split(rng)
        cfg = self.config
        noise = jax.random.uniform(
            noise_rng,
            (robot.NUM_JOINTS,),
            minval=-cfg.init_joint_noise,
            maxval=cfg.init_joint_noise,
        )
        joints = self._home_qpos[7:] + noise
        locked0 = fault.active(jnp.float32(0.0))
        joints = jnp.where(locked0, fault.lock_angle, joints)
        qpos = self._home_qpos.at[7:].set(joints)
        if cfg.init_yaw_noise > 0:  # a static branch: without it the reset is the one before
            yaw0 = jax.random.uniform(
                jax.random.fold_in(noise_rng, 1), (),
                minval=-cfg.init_yaw_noise, maxval=cfg.init_yaw_noise,
            )  # fmt: skip
            turn = jnp.stack([jnp.cos(yaw0 / 2), 0.0, 0.0, jnp.sin(yaw0 / 2)])
            qpos = qpos.at[3:7].set(quat_mul(turn, qpos[3:7]))  # about the world z axis
        model = self.model_for(fault)
        data = self._home_data.replace(
            qpos=qpos,
            qvel=jnp.zeros_like(self._home_data.qvel),
            ctrl=jnp.zeros_like(self._home_data.ctrl),
            eq_active=locked0,
            time=jnp.zeros_like(self._home_data.time),
        )
        if cfg.yaw_torque_max > 0 or cfg.lateral_force_max > 0:  # static, as the heading noise
            torque = jax.random.uniform(
                jax.random.fold_in(noise_rng, 2), (),
                minval=-cfg.yaw_torque_max, maxval=cfg.yaw_torque_max,
            )  # fmt: skip
            force = 0.0
            if cfg.lateral_force_max > 0:  # its own key: the torques drawn stay the same
                force = jax.random.uniform(
                    jax.random.fold_in(noise_rng, 3), (),
                    minval=-cfg.lateral_force_max, maxval=cfg.lateral_force_max,
                )  # fmt: skip
            data = self.with_torso_push(data, push_scale * torque, push_scale * force)
        if kinematics:
            data = mjx.kinematics(model, data)
        foot_force = jnp.full((robot.NUM_LEGS,), robot.TOTAL_MASS * 9.81 / 4, jnp.float32)
        foot_contact = (foot_force > cfg.contact_force_threshold).astype(jnp.float32)
        gait_state = gait.init_gait_state(locked0, 0.0)
        _, q_ref = gait.reference_targets(gait_state, jnp.float32(0.0), foot_force, cfg.gait)
        obs = observe(data.qpos, data.qvel, foot_contact)
        zero = jnp.float32(0.0)
        info = {
            "rng": rng,
            "fault": fault,
            "task_id": jnp.asarray(task_id, jnp.int32),
            "gait": gait_state,
            "time": zero,
            "step": jnp.int32(0),
            "terminated": zero,
            "truncated": zero,
            "nan_reset": zero,
            "foot_contact": foot_contact,
            "foot_force_z": foot_force,
            "base_pos": data.qpos[0:3],
            "foot_pos": feet_world_positions(qpos),
            "yaw": obs[OBS_SLICES["rpy"]][2],
            "q_ref": q_ref,
            "q_target": q_ref,
            "next_obs": obs,
        }
        metrics = {f"reward/{k}": zero for k in REWARD_TERMS}
        return State(data=data, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (``ctrl_dt`` s) with policy ``action`` (12,) in [-1, 1].

        An environment whose physics turned non-finite or exploded comes back reset (same
        fault), with ``done = 1``, ``reward = 0`` and ``info["nan_reset"] = 1``.
        """
        stepped, exploded = self.step_unchecked(state, action)
        return _where(exploded, self._exploded_state(state, state.info["fault"]), stepped)

    def step_unchecked(self, state: State, action: jax.Array) -> tuple[State, jax.Array]:
        """``step`` without the explosion reset: (next state, exploded flag). The state may
        hold NaN where the flag is set; callers must replace it (``VecEnv`` does)."""
        cfg = self.config
        info = state.info
        fault: Fault = info["fault"]
        time = info["time"]
        locked = fault.active(time)
        gait_state = gait.set_reference_leg(info["gait"], locked, time, cfg.gait)
        gait_state, q_ref = gait.reference_targets(
            gait_state, time, info["foot_force_z"], cfg.gait, info["yaw"]
        )
        q_target = actions.joint_targets(action, q_ref, cfg.action)
        model = self.model_for(fault)
        data0 = state.data.replace(eq_active=locked)
        feet_before = info["foot_pos"]
        data, power = self.physics(model, data0, q_target, locked)

        foot_force = self.foot_force_z(data)
        foot_contact = (foot_force > cfg.contact_force_threshold).astype(jnp.float32)
        obs = observe(data.qpos, data.qvel, foot_contact)
        rpy = obs[OBS_SLICES["rpy"]]
        feet_after = feet_world_positions(data.qpos)
        foot_vel_x = (feet_after[:, 0] - feet_before[:, 0]) / cfg.ctrl_dt
        heights = data.site_xpos[self._body_point_ids, 2]
        terms = reward_terms(
            cfg,
            StepQuantities(
                base_vel_world=data.qvel[0:3],
                rpy=rpy,
                foot_vel_x=foot_vel_x,
                power=power,
                point_heights=heights,
                foot_contact=foot_contact,
                joint_pos=data.qpos[7:],
            ),
        )
        reward = sum(terms.values())

        step_count = info["step"] + 1
        fallen = has_fallen(cfg, data.qpos[2], rpy)
        truncated = step_count >= self.episode_steps
        exploded = (
            ~jnp.all(jnp.isfinite(data.qpos))
            | ~jnp.all(jnp.isfinite(data.qvel))
            | ~jnp.all(jnp.isfinite(obs))
            | ~jnp.isfinite(reward)
            | jnp.any(jnp.abs(data.qvel[6:]) > cfg.max_joint_speed)
        )
        new_info = dict(info)
        new_info.update(
            gait=gait_state,
            time=time + cfg.ctrl_dt,
            step=step_count,
            terminated=fallen.astype(jnp.float32),
            truncated=(truncated & ~fallen).astype(jnp.float32),
            nan_reset=jnp.float32(0.0),
            foot_contact=foot_contact,
            foot_force_z=foot_force,
            base_pos=data.qpos[0:3],
            foot_pos=feet_after,
            yaw=rpy[2],
            q_ref=q_ref,
            q_target=q_target,
            next_obs=obs,
        )
        stepped = State(
            data=data,
            obs=obs,
            reward=reward,
            done=(fallen | truncated).astype(jnp.float32),
            metrics={f"reward/{k}": v for k, v in terms.items()},
            info=new_info,
        )
        return stepped, exploded

    def _exploded_state(self, state: State, fault: Fault) -> State:
        """What ``step`` returns for an env whose physics blew up: a fresh reset, flagged."""
        rng, reset_rng = jax.random.split(state.info["rng"])
        fresh = self.reset(reset_rng, fault, state.info["task_id"])
        info = dict(fresh.info)
        info.update(rng=rng, nan_reset=jnp.float32(1.0), truncated=jnp.float32(1.0))
        return fresh.replace(done=jnp.float32(1.0), info=info)


def feet_world_positions(qpos: jax.Array) -> jax.Array:
    """(4, 3) world positions (m) of the foot centres (the ``<leg>_foot_site`` sites) for a
    full ``qpos`` (19,): base position + base rotation @ the closed-form leg FK
    (:func:`faultquad.envs.gait.legs_fk`); equals ``mjx.kinematics`` without running it."""
    rot = quat_to_mat(qpos[3:7])
    return qpos[0:3] + gait.legs_fk(qpos[7:]) @ rot.T


# The mjx.Data fields that carry state from one physics step to the next; mjx.step recomputes
# every other field (kinematics, contacts, constraint rows, forces) from these before use.
DATA_STATE_FIELDS: tuple[str, ...] = (
    "time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state", "ctrl",
    "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos", "mocap_quat", "userdata",
)  # fmt: skip


class VecEnv:
    """A batch of environments with auto-reset; each reset draws a fault from ``fault_set``
    (its lock angles moved by up to ``lock_angle_spread`` rad, :meth:`FaultSet.sample`).

    ``info["next_obs"]`` holds the true next observation of the transition just taken (before an
    auto-reset replaced ``obs``); ``info["nan_reset"]`` marks transitions that must not be learnt
    from.
    """

    def __init__(
        self,
        env: FaultQuadEnv,
        fault_set: FaultSet,
        num_envs: int,
        lock_angle_spread: float = 0.0,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if not lock_angle_spread >= 0.0:
            raise ValueError(f"lock_angle_spread must be >= 0 rad, got {lock_angle_spread}")
        self.env = env
        self.fault_set = fault_set
        self.num_envs = num_envs
        self.lock_angle_spread = float(lock_angle_spread)

    def _reset_one(
        self, rng: jax.Array, kinematics: bool = True, push_scale: jax.Array | float = 1.0
    ) -> State:
        fault_rng, reset_rng = jax.random.split(rng)
        task_id, fault = self.fault_set.sample(fault_rng, lock_angle_spread=self.lock_angle_spread)
        return self.env.reset(
            reset_rng, fault, task_id, kinematics=kinematics, push_scale=push_scale
        )

    def reset(self, rng: jax.Array, push_scale: jax.Array | float = 1.0) -> State:
        """Reset all ``num_envs`` environments, each with a fault drawn uniformly
        (``push_scale``: see :meth:`FaultQuadEnv.reset`)."""
        one = functools.partial(self._reset_one, push_scale=push_scale)
        return jax.vmap(one)(jax.random.split(rng, self.num_envs))

    def step(self, state: State, action: jax.Array, push_scale: jax.Array | float = 1.0) -> State:
        """Step every environment; those that are done are reset with a newly drawn fault
        (their new episodes' training pushes scaled by ``push_scale``, one for the batch).

        The reset costs no kinematics and no select over the derived fields of ``data``: a done
        environment gets the new episode's :data:`DATA_STATE_FIELDS`, observation and ``info``,
        while its derived fields (``xpos``, contacts, ...) stay those of the last step until the
        next ``mjx.step`` recomputes them from the state (nothing reads them in between; call
        ``env.reset`` for a fully consistent ``Data``). Only when some environment exploded are
        the derived fields of the exploded ones replaced too (a batch-level ``lax.cond``), so no
        NaN leaves ``step``.
        """

        def one(s: State, a: jax.Array) -> tuple[State, State, jax.Array]:
            stepped, exploded = self.env.step_unchecked(s, a)
            rng, reset_rng = jax.random.split(stepped.info["rng"])
            fresh = self._reset_one(reset_rng, False, push_scale)  # done and exploded
            zero = jnp.float32(0.0)
            # The transition's own record; an exploded one is flagged, zeroed and not learnt.
            record = {
                "terminated": jnp.where(exploded, zero, stepped.info["terminated"]),
                "truncated": jnp.where(exploded, 1.0, stepped.info["truncated"]),
                "nan_reset": exploded.astype(jnp.float32),
                "next_obs": jnp.where(exploded, fresh.obs, stepped.info["next_obs"]),
                "rng": rng,
            }
            done = (stepped.done > 0) | exploded
            stepped = stepped.replace(
                obs=jnp.where(done, fresh.obs, stepped.obs),
                reward=jnp.where(exploded, zero, stepped.reward),
                done=jnp.where(exploded, 1.0, stepped.done),
                metrics={k: jnp.where(exploded, zero, v) for k, v in stepped.metrics.items()},
                info=_where(done, {**fresh.info, **record}, {**stepped.info, **record}),
            )
            return stepped, fresh, exploded

        stepped, fresh, exploded = jax.vmap(one)(state, action)
        done = stepped.done > 0
        data = stepped.data
        state_fields = {f: getattr(data, f) for f in DATA_STATE_FIELDS}
        new = _where(done, {f: getattr(fresh.data, f) for f in DATA_STATE_FIELDS}, state_fields)
        data = data.replace(**new)
        derived = [f.name for f in dataclasses.fields(data) if f.name not in DATA_STATE_FIELDS]

        def scrub(d: mjx.Data) -> mjx.Data:
            vals = _where(
                exploded,
                {f: getattr(fresh.data, f) for f in derived},
                {f: getattr(d, f) for f in derived},
            )
            return d.replace(**vals)

        data = jax.lax.cond(jnp.any(exploded), scrub, lambda d: d, data)
        return stepped.replace(data=data)


def _where(cond: jax.Array, if_true: Any, if_false: Any) -> Any:
    """Leafwise select of two pytrees; ``cond`` is per environment (a scalar inside a vmap, or
    (N,) over a batch) and broadcast over each leaf's trailing axes."""

    def sel(a: jax.Array, b: jax.Array) -> jax.Array:
        c = jnp.reshape(cond, cond.shape + (1,) * (jnp.ndim(b) - cond.ndim))
        return jnp.where(c, a, b)

    return jax.tree.map(sel, if_true, if_false)


def make_env(config: EnvConfig | None = None, **overrides: Any) -> FaultQuadEnv:
    """Build the default-scene env; keyword overrides replace top-level EnvConfig fields."""
    cfg = dataclasses.replace(config or EnvConfig(), **overrides)
    return FaultQuadEnv(cfg)
