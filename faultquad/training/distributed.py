"""Device mesh, multi-host start-up and pytree placement for sharded training and evaluation.

One code path for 1…N devices: a 1-D mesh on the axis :data:`AXIS` (:func:`make_mesh`; with one
device the programs are exactly the unsharded ones), :func:`place` / :func:`to_host` for global
pytrees, :func:`maybe_initialize_distributed` and :func:`is_main_process` for multi-host runs.
What is sharded, the launcher variables and launch examples: docs/architecture.md
("Multi-device and multi-host").
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "d"  # the one mesh axis

_INITIALIZED = False


def _launcher() -> str | None:
    """Which launcher's variables are present (None: a plain single-process start)."""
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return "jax"
    if int(env.get("SLURM_NTASKS", "1") or 1) > 1 and "SLURM_STEP_ID" in env:
        return "slurm"
    if int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
        return "ompi"
    return None


def maybe_initialize_distributed() -> bool:
    """``jax.distributed.initialize()`` if a multi-process launcher is detected (the variables:
    docs/architecture.md, "Multi-device and multi-host"); idempotent. Call it before anything
    touches a JAX device. True when a multi-process runtime was (or already had been) started."""
    global _INITIALIZED
    if _INITIALIZED:
        return True
    launcher = _launcher()
    if launcher is None:
        return False
    if launcher == "jax":
        env = os.environ
        missing = [k for k in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if k not in env]
        if missing:
            raise RuntimeError(
                f"JAX_COORDINATOR_ADDRESS is set but {', '.join(missing)} is not; set all of "
                "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID"
            )
        local = env.get("JAX_LOCAL_DEVICE_IDS")
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env["JAX_PROCESS_ID"]),
            local_device_ids=[int(i) for i in local.split(",")] if local else None,
        )
    else:  # SLURM / Open MPI: JAX reads the cluster from the launcher's variables
        jax.distributed.initialize()
    _INITIALIZED = True
    return True


def is_main_process() -> bool:
    """True on process 0, the one that logs, checkpoints and writes results."""
    return jax.process_index() == 0


def resolve_num_devices(num_devices: int | None) -> int:
    """``None`` or 0 -> every device (of every process); otherwise checked against them."""
    available = jax.device_count()
    n = available if not num_devices else int(num_devices)
    if not 1 <= n <= available:
        raise ValueError(f"num_devices={num_devices}: only {available} device(s) available")
    if jax.process_count() > 1 and n != available:
        raise ValueError(
            f"num_devices={n}: a multi-process run must use all {available} devices (0)"
        )
    return n


def make_mesh(num_devices: int | None = None) -> Mesh:
    """1-D mesh (axis :data:`AXIS`) over the first ``num_devices`` devices (None/0: all)."""
    n = resolve_num_devices(num_devices)
    return Mesh(np.asarray(jax.devices()[:n]), (AXIS,))


def check_divisible(what: str, value: int, num_devices: int) -> None:
    """Clear error unless ``value`` (named ``what``) is a multiple of the device count."""
    if value % num_devices:
        raise ValueError(
            f"{what}={value} is not a multiple of num_devices={num_devices}; choose {what} as "
            f"a multiple of {num_devices} (e.g. {max(1, round(value / num_devices)) * num_devices})"
            " or change num_devices"
        )


def sharded_spec(axis: int) -> P:
    """PartitionSpec splitting array axis ``axis`` over the devices."""
    return P(*([None] * axis), AXIS)


def is_spec(x: Any) -> bool:
    return isinstance(x, P)


def shardings(mesh: Mesh, specs: Any) -> Any:
    """The NamedSharding tree of a PartitionSpec tree."""
    return jax.tree.map(lambda s: NamedSharding(mesh, s), specs, is_leaf=is_spec)


def place(tree: Any, sharding_tree: Any) -> Any:
    """Put a pytree (host or device arrays holding the *global* values, the same on every
    process) onto its shardings. Multi-process safe: each process fills its own shards."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding_tree)

    def one(x: Any, s: NamedSharding) -> jax.Array:
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return jax.device_put(x, s)
        a = np.asarray(x)
        return jax.make_array_from_callback(a.shape, s, lambda idx: a[idx])

    return jax.tree.map(one, tree, sharding_tree)


def to_host(tree: Any) -> Any:
    """The global values of a (possibly multi-process) sharded pytree, on every process."""
    if jax.process_count() == 1:
        return tree
    return multihost_utils.process_allgather(tree, tiled=True)


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def pad_to_multiple(n: int, num_devices: int) -> int:
    """Smallest multiple of ``num_devices`` >= ``n``."""
    return -(-n // num_devices) * num_devices


def axis_mean(x: Any, axis_name: str | None) -> Any:
    """``jax.lax.pmean`` over ``axis_name``; identity when None (unsharded)."""
    return x if axis_name is None else jax.lax.pmean(x, axis_name)


def axis_sum(x: Any, axis_name: str | None) -> Any:
    """``jax.lax.psum`` over ``axis_name``; identity when None (unsharded)."""
    return x if axis_name is None else jax.lax.psum(x, axis_name)


def device_key(key: jax.Array, axis_name: str | None) -> jax.Array:
    """A per-device rng key: ``fold_in(key, device index)``; ``key`` itself when unsharded or
    on a 1-device axis (so a 1-device mesh reproduces the unsharded program's numbers)."""
    if axis_name is None or jax.lax.psum(1, axis_name) == 1:
        return key
    return jax.random.fold_in(key, jax.lax.axis_index(axis_name))


__all__: list[str] = [
    "AXIS",
    "axis_mean",
    "axis_sum",
    "check_divisible",
    "device_key",
    "is_main_process",
    "make_mesh",
    "maybe_initialize_distributed",
    "pad_to_multiple",
    "place",
    "replicated_sharding",
    "resolve_num_devices",
    "sharded_spec",
    "shardings",
    "to_host",
]
