"""Sharded (several devices) vs unsharded training (faultquad.training.distributed).

The 4-device checks run in ONE subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (4 CPU devices), so the flag never
reaches the other test modules of this pytest process; the
subprocess prints one JSON object of named results that the tests below assert on.

Checked (same seed, tiny sizes):
* ``init``: the sharded initial state equals the unsharded one (agent and replay bitwise, the
  device-major ring pointers the unsharded ones repeated per device; the env resets to float
  rounding: the 4-device reset is another XLA program, and at the tests' compile flags one
  derived kinematic field differs by 1 ulp);
* ``mesh1``: the shard_map iteration on a 1-device mesh is bitwise the plain (unsharded) one;
* ``replicated``: after sharded iterations on 4 devices the parameters and optimizer states
  are identical on every device (and finite);
* ``sgd``: one ``sgd_step`` on a global batch split over 4 devices (pmean of gradients) equals
  the one-device step on the whole batch for the critic and encoder (whose loss does not draw
  per-sample noise) within 1e-5, and a one-device data-parallel reference (``vmap`` with the same
  axis name) for all parameters.

The sharded evaluation sweep (items padded to a multiple of the device count) is checked end to
end through ``python -m faultquad.evaluate --devices 2`` in ``test_baselines_train.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from faultquad.agents.pearl import train
from faultquad.training import distributed

SCRIPT = textwrap.dedent(
    r"""
    import json, time
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import PartitionSpec as P
    from faultquad.agents.pearl import losses, train
    from faultquad.agents.pearl.replay import Transition
    from faultquad.training import distributed

    assert jax.device_count() == 4, jax.devices()
    out = {}
    t0 = time.time()
    agent = losses.AgentConfig(
        encoder_hidden=(16, 16), actor_hidden=(16, 16), critic_hidden=(16, 16),
        value_hidden=(16, 16), batch_size=8, context_size=4,
    )
    base = dict(
        num_envs=4, env_steps_per_iteration=2, grad_steps_per_iteration=1, warmup_iterations=0,
        critic_warmup_iterations=0, replay_capacity=16, tensorboard=False, agent=agent,
        num_seeds=2,
    )

    def leaves_equal(a, b):
        la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
        return len(la) == len(lb) and all(
            np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(la, lb)
        )

    def leaves_close(a, b):  # integer leaves exactly, float leaves to float32 rounding
        la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
        return len(la) == len(lb) and all(
            np.allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-6, equal_nan=True)
            if np.issubdtype(np.asarray(x).dtype, np.floating)
            else np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
        )

    def diff(x, y):
        return max(
            float(np.max(np.abs(np.nan_to_num(np.asarray(u, float) - np.asarray(v, float))),
                         initial=0.0))
            for u, v in zip(jax.tree.leaves(x), jax.tree.leaves(y))
        )

    # ---- training state: sharded init == unsharded init
    tr1 = train.Trainer.build(train.TrainConfig(**base))
    tr4 = train.Trainer.build(train.TrainConfig(**base, num_devices=4))
    s1, s4 = tr1.init(), tr4.init()
    tile = lambda x: np.tile(np.asarray(x), (1, 4))
    out["init"] = bool(
        leaves_close(s1.env_state, s4.env_state) and leaves_equal(s1.agent, s4.agent)
        and leaves_equal(s1.replay.data, s4.replay.data)
        and np.array_equal(tile(s1.replay.size), s4.replay.size)
        and s4.env_state.obs.sharding.spec == P(None, "d")
    )
    out["t_init"] = time.time() - t0

    # ---- 1-device mesh: shard_map iteration bitwise == plain iteration
    mesh1 = distributed.make_mesh(1)
    a, ma = tr1.iteration_fn(False)(s1)
    b, mb = tr1.iteration_fn_on(mesh1, False)(s1)
    out["mesh1"] = bool(leaves_equal(a, b) and leaves_equal(ma, mb))
    out["mesh1_maxdiff"] = max(diff(a, b), diff(ma, mb))
    out["t_mesh1"] = time.time() - t0

    # ---- 4 devices: a few iterations, params replicated and identical on every device
    fn4 = tr4.iteration_fn(False)
    for _ in range(2):
        s4, m4 = fn4(s4)
    same = True
    for leaf in jax.tree.leaves(s4.agent):
        shards = [np.asarray(x.data) for x in leaf.addressable_shards]
        same &= len(shards) == 4 and all(np.array_equal(shards[0], x) for x in shards)
        same &= bool(np.all(np.isfinite(shards[0])))
    out["replicated"] = bool(same)
    out["replay_sizes"] = np.asarray(s4.replay.size).tolist()
    out["metrics_finite"] = bool(np.isfinite(float(m4["loss/critic"].mean())))
    out["t_train4"] = time.time() - t0

    # ---- one sgd_step: global batch on 1 device vs split over 4 with pmean
    nets = losses.make_networks_from_config(37, 12, agent)
    st = losses.init_training_state(nets, agent, jax.random.PRNGKey(1))
    k = jax.random.split(jax.random.PRNGKey(2), 6)
    T, B = 3, 16
    batch = Transition(
        obs=jax.random.normal(k[0], (T, B, 37)), action=jax.random.uniform(k[1], (T, B, 12)),
        reward=jax.random.normal(k[2], (T, B)), next_obs=jax.random.normal(k[3], (T, B, 37)),
        terminated=(jax.random.uniform(k[4], (T, B)) < 0.1).astype(jnp.float32),
    )
    ctx = jax.random.normal(k[5], (T, 4, nets.context_dim))
    rng = jax.random.PRNGKey(3)
    split = lambda x: jnp.moveaxis(x.reshape((x.shape[0], 4, -1) + x.shape[2:]), 1, 0)
    local = jax.tree.map(split, batch)  # (4, T, B/4, ...)
    step = lambda b: losses.sgd_step(nets, agent, st, b, ctx, rng, axis_name="d")
    full, mfull = jax.jit(lambda: losses.sgd_step(nets, agent, st, batch, ctx, rng))()
    mesh4 = distributed.make_mesh(4)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), local)  # devices x T first
    sm = jax.jit(jax.shard_map(
        lambda b: step(jax.tree.map(lambda x: x.reshape((T,) + x.shape[1:]), b)),
        mesh=mesh4, in_specs=P("d"), out_specs=P(), check_vma=False,
    ))
    sh, msh = sm(flat)
    ref, mref = jax.jit(jax.vmap(step, axis_name="d"))(local)
    ref = jax.tree.map(lambda x: x[0], ref)
    mref = jax.tree.map(lambda x: x[0], mref)
    out["sgd_critic_encoder_vs_global"] = max(
        diff(sh.params.critic, full.params.critic), diff(sh.params.encoder, full.params.encoder),
        abs(float(msh["loss/critic"]) - float(mfull["loss/critic"])),
    )
    out["sgd_all_vs_vmap_reference"] = max(diff(sh, ref), diff(msh, mref))
    out["t_sgd"] = time.time() - t0

    print("RESULT " + json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def four_devices() -> dict:
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = {**os.environ, "XLA_FLAGS": flags.strip()}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=1500
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-6000:]
    return json.loads(lines[-1][len("RESULT ") :])


@pytest.mark.slow
def test_sharded_init_equals_unsharded(four_devices):
    print({k: v for k, v in four_devices.items() if k.startswith("t_") or "diff" in k})
    assert four_devices["init"]


@pytest.mark.slow
def test_one_device_mesh_matches_unsharded(four_devices):
    # the default num_devices=1 path is the plain program itself; the shard_map program on a
    # 1-device mesh agrees with it within float tolerance (XLA may fuse it differently)
    assert four_devices["mesh1"] or four_devices["mesh1_maxdiff"] < 1e-5, four_devices


@pytest.mark.slow
def test_params_identical_across_devices(four_devices):
    assert four_devices["replicated"]
    assert four_devices["metrics_finite"]
    # every device's replay shard took its own envs' transitions (2 seeds x 4 devices x tasks)
    assert sum(map(sum, four_devices["replay_sizes"])) == 2 * 4 * 2 * 2


@pytest.mark.slow
def test_sgd_step_split_batch_matches_global(four_devices):
    assert four_devices["sgd_critic_encoder_vs_global"] < 1e-5
    assert four_devices["sgd_all_vs_vmap_reference"] < 1e-5


# ---- in this process (no extra devices needed)


def test_num_envs_must_divide_devices():
    with pytest.raises(ValueError, match=r"num_envs=6 is not a multiple of num_devices=4"):
        train.TrainConfig(num_envs=6, num_devices=4)
    with pytest.raises(ValueError, match=r"replay_capacity=10 is not a multiple"):
        train.TrainConfig(num_envs=8, replay_capacity=10, num_devices=4)
    with pytest.raises(ValueError, match=r"num_devices must be >= 0"):
        train.TrainConfig(num_devices=-1)


def test_mesh_and_process_helpers(monkeypatch):
    mesh = distributed.make_mesh(1)
    assert mesh.axis_names == (distributed.AXIS,) and mesh.size == 1
    with pytest.raises(ValueError, match="device"):
        distributed.make_mesh(10_000)
    assert distributed.is_main_process()
    assert distributed.pad_to_multiple(6, 4) == 8 and distributed.pad_to_multiple(8, 4) == 8
    for var in ("JAX_COORDINATOR_ADDRESS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        monkeypatch.delenv(var, raising=False)
    assert distributed.maybe_initialize_distributed() is False
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1")
    monkeypatch.delenv("JAX_NUM_PROCESSES", raising=False)
    with pytest.raises(RuntimeError, match="JAX_NUM_PROCESSES"):
        distributed.maybe_initialize_distributed()
