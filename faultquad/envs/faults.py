"""Motor-lock faults as per-environment data (docs/method.md §3).

:class:`Fault` (per motor: lock mask, angle, onset), :class:`FaultSet` (a task set, its index the
task id; :meth:`FaultSet.sample`) and the spec parsers :func:`parse_fault` and
:func:`parse_fault_set` (``HR_knee``, ``HR_knee@1.2:2.5``, ``FL_hip+HR_knee``, ``train,none``).
Spec syntax and named sets: docs/architecture.md ("Faults").
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from faultquad.envs import robot

DEFAULT_LOCK_ANGLE_BY_KIND = {"abd": 0.0, "hip": -0.9, "knee": 1.8}  # rad

TRAIN_LOCKS: tuple[str, ...] = ("FL_hip", "FL_knee", "FR_hip", "FR_knee")
TEST_LOCKS: tuple[str, ...] = ("HL_hip", "HL_knee", "HR_hip", "HR_knee")
ALL8_LOCKS: tuple[str, ...] = TRAIN_LOCKS + TEST_LOCKS
ALL12_LOCKS: tuple[str, ...] = ALL8_LOCKS + tuple(f"{leg}_abd" for leg in robot.LEG_NAMES)
HEALTHY = "none"
NAMED_SETS: dict[str, tuple[str, ...]] = {
    HEALTHY: (HEALTHY,),
    "train": TRAIN_LOCKS,
    "test": TEST_LOCKS,
    "all8": ALL8_LOCKS,
    "all12": ALL12_LOCKS,
}

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LOCK_RE = re.compile(
    rf"^(?P<motor>[A-Za-z_]+)(?:@(?P<angle>{_NUMBER}))?(?::(?P<onset>{_NUMBER}))?$"
)


class FaultSpecError(ValueError):
    """A fault spec that cannot be parsed; the message says what is allowed."""


@struct.dataclass
class Fault:
    """Per-motor lock data; arrays of shape (..., 12) in joint order.

    Attributes:
      lock_mask: bool, True where the motor is (or will be) locked.
      lock_angle: float32 rad, the angle a locked joint is held at (ignored where unlocked).
      onset_s: float32 s, the episode time from which the lock holds (0 = from the start).
    """

    lock_mask: jax.Array
    lock_angle: jax.Array
    onset_s: jax.Array

    def active(self, time_s: jax.Array) -> jax.Array:
        """Mask of the locks in force at episode time ``time_s`` (s)."""
        return self.lock_mask & (jnp.asarray(time_s)[..., None] >= self.onset_s)


def healthy() -> Fault:
    """The fault with no locked motor."""
    return Fault(
        lock_mask=jnp.zeros(robot.NUM_JOINTS, bool),
        lock_angle=jnp.asarray(robot.J_INIT, jnp.float32),
        onset_s=jnp.zeros(robot.NUM_JOINTS, jnp.float32),
    )


def _allowed_text() -> str:
    return (
        f"allowed: a motor name ({', '.join(robot.JOINT_NAMES)}), optionally '@ANGLE' (rad) and "
        f"':ONSET' (s), several joined with '+', or a named set ({', '.join(NAMED_SETS)}); "
        "separate faults with ','"
    )


def parse_fault(spec: str) -> tuple[str, Fault]:
    """Parse one fault (``none`` or motors joined by ``+``) into (canonical name, Fault)."""
    text = spec.strip()
    if not text:
        raise FaultSpecError(f"empty fault spec; {_allowed_text()}")
    if text == HEALTHY:
        return HEALTHY, healthy()
    mask = np.zeros(robot.NUM_JOINTS, bool)
    angle = np.asarray(robot.J_INIT, np.float64).copy()
    onset = np.zeros(robot.NUM_JOINTS)
    names = []
    for part in text.split("+"):
        match = _LOCK_RE.match(part.strip())
        if match is None:
            raise FaultSpecError(
                f"malformed lock {part!r} in fault spec {spec!r}; {_allowed_text()}"
            )
        motor = match["motor"]
        if motor not in robot.JOINT_NAMES:
            if motor in NAMED_SETS:
                raise FaultSpecError(
                    f"named set {motor!r} cannot be combined with '+' or '@' in {spec!r}; "
                    f"{_allowed_text()}"
                )
            raise FaultSpecError(
                f"unknown motor {motor!r} in fault spec {spec!r}; {_allowed_text()}"
            )
        j = robot.JOINT_NAMES.index(motor)
        if mask[j]:
            raise FaultSpecError(f"motor {motor!r} appears twice in fault spec {spec!r}")
        kind = robot.JOINT_KINDS[j % 3]
        value = (
            DEFAULT_LOCK_ANGLE_BY_KIND[kind] if match["angle"] is None else float(match["angle"])
        )
        lo, hi = robot.JOINT_RANGE[j]
        if not lo <= value <= hi:
            raise FaultSpecError(
                f"lock angle {value} rad for {motor} is outside the joint's range [{lo}, {hi}] rad"
            )
        start = 0.0 if match["onset"] is None else float(match["onset"])
        if start < 0.0:
            raise FaultSpecError(f"onset {start} s for {motor} must be >= 0")
        mask[j], angle[j], onset[j] = True, value, start
        names.append(part.strip())
    fault = Fault(
        lock_mask=jnp.asarray(mask),
        lock_angle=jnp.asarray(angle, jnp.float32),
        onset_s=jnp.asarray(onset, jnp.float32),
    )
    return "+".join(names), fault


@struct.dataclass
class FaultSet:
    """An ordered list of named faults stacked along axis 0 (a task set for meta-RL).

    The index into the set is the task id carried by each environment.
    """

    faults: Fault  # arrays (num_faults, 12)
    names: tuple[str, ...] = struct.field(pytree_node=False)

    @property
    def size(self) -> int:
        return len(self.names)

    def __getitem__(self, index: jax.Array | int) -> Fault:
        return jax.tree.map(lambda x: x[index], self.faults)

    def sample(
        self, rng: jax.Array, shape: Sequence[int] = (), lock_angle_spread: float = 0.0
    ) -> tuple[jax.Array, Fault]:
        """Draw task ids uniformly and return (task_id int32, the matching Faults).

        ``lock_angle_spread`` (rad) > 0 moves every lock angle by an offset drawn uniformly in
        [-spread, spread] (clipped to the joint's range): the task id stays, the angle varies.
        """
        if lock_angle_spread <= 0.0:  # the task draw alone, from the whole key
            task_id = jax.random.randint(rng, tuple(shape), 0, self.size, dtype=jnp.int32)
            return task_id, self[task_id]
        id_rng, angle_rng = jax.random.split(rng)
        task_id = jax.random.randint(id_rng, tuple(shape), 0, self.size, dtype=jnp.int32)
        return task_id, spread_lock_angles(angle_rng, self[task_id], lock_angle_spread)


def spread_lock_angles(rng: jax.Array, fault: Fault, spread: float) -> Fault:
    """``fault`` with each locked joint's angle moved by U(-spread, spread) rad, clipped to the
    joint range (unlocked joints keep theirs)."""
    offset = jax.random.uniform(rng, fault.lock_angle.shape, minval=-spread, maxval=spread)
    offset = jnp.where(fault.lock_mask, offset, 0.0)
    lo, hi = jnp.asarray(robot.JOINT_RANGE[:, 0]), jnp.asarray(robot.JOINT_RANGE[:, 1])
    angle = jnp.clip(fault.lock_angle + offset, lo, hi).astype(fault.lock_angle.dtype)
    return fault.replace(lock_angle=angle)


def parse_fault_set(spec: str | Sequence[str]) -> FaultSet:
    """Parse a comma-separated list of faults and named sets into a :class:`FaultSet`.

    Duplicates are refused, so task ids are unambiguous.
    """
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    names: list[str] = []
    faults: list[Fault] = []
    for item in items:
        item = item.strip()
        expanded = NAMED_SETS.get(item, (item,))
        for one in expanded:
            name, fault = parse_fault(one)
            if name in names:
                raise FaultSpecError(f"fault {name!r} is listed twice in {spec!r}")
            names.append(name)
            faults.append(fault)
    if not faults:
        raise FaultSpecError(f"fault spec {spec!r} names no fault; {_allowed_text()}")
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *faults)
    return FaultSet(faults=stacked, names=tuple(names))


def lock_set(name: str) -> tuple[str, ...]:
    """The motor names of a named set (``train``, ``test``, ``all8``, ``all12``, ``none``)."""
    if name not in NAMED_SETS:
        raise FaultSpecError(f"unknown lock set {name!r}; allowed: {', '.join(NAMED_SETS)}")
    return NAMED_SETS[name]
