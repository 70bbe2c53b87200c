"""Trace time of a source's sweep: the vmap layout of eval/sweep.py (seed x flattened
lock*episode) against the three-level layout (lock, seed, episode), and their records compared.

    python experiments/bench_sweep_trace.py [--run RUN_DIR] [--out FILE.md]

Without --run it trains a tiny two-seed ref_metarl run first (about a minute on a CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from faultquad.agents.pearl import train
from faultquad.agents.pearl.losses import AgentConfig
from faultquad.envs import faults
from faultquad.eval import agents, sources, sweep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="a trained run directory (default: train a tiny one)")
    ap.add_argument("--out", help="write the table here too")
    args = ap.parse_args()
    run = args.run
    if run is None:
        small = AgentConfig(encoder_hidden=(16, 16), actor_hidden=(16, 16),
                            critic_hidden=(16, 16), value_hidden=(16, 16), batch_size=8,
                            context_size=4)  # fmt: skip
        cfg = train.TrainConfig(num_envs=4, iterations=1, warmup_iterations=0, num_seeds=2,
                                env_steps_per_iteration=4, grad_steps_per_iteration=1,
                                replay_capacity=64, tensorboard=False, agent=small,
                                run_root=tempfile.mkdtemp(), name="tiny")  # fmt: skip
        run = str(train.train(cfg, quiet=True))
    src = sources.load_source(run)
    fs = faults.parse_fault_set("none,HR_knee,HL_hip")
    env_cfg = dataclasses.replace(src.env_config, episode_length_s=1.0)
    proto = agents.Protocol(explore_steps=20)
    seeds, episodes = min(2, src.num_trained_seeds), 3
    params = sweep.seed_params(src, seeds)
    keys = sweep.episode_keys(0, seeds, episodes)

    # the layout of eval/sweep.py, traced first, so the three-level trace below profits from
    # any cached inner traces
    _, two_level = sweep.sweep_fn(src, env_cfg, proto, False)
    _, batched = sweep.batched_episode_fn(src, env_cfg, proto, False)
    t = time.perf_counter()
    jax.jit(batched).trace(params, *sweep.flatten_lock_episode(fs.faults, keys))
    trace2 = time.perf_counter() - t
    _, ep = sweep._build(src, env_cfg, proto, False, False)
    over_e = jax.vmap(ep, in_axes=(None, None, 0))
    over_s = jax.vmap(over_e, in_axes=(src.agent.seed_axes, None, 0))
    three = jax.jit(jax.vmap(over_s, in_axes=(None, 0, None)))
    t = time.perf_counter()
    three.trace(params, fs.faults, keys)
    trace3 = time.perf_counter() - t
    rec3 = jax.device_get(three(params, fs.faults, keys))
    rec2 = two_level(params, fs.faults, keys)
    equal = all(np.array_equal(np.asarray(rec3[k]), rec2[k], equal_nan=True) for k in rec3)
    lines = [
        f"device: {jax.devices()[0].device_kind}; source: {Path(run).name}, 3 locks x "
        f"{seeds} seeds x {episodes} episodes, {env_cfg.episode_length_s} s episodes",
        "",
        "| vmap layout | trace (s) |",
        "| --- | --- |",
        f"| seed x (lock*episode), eval/sweep.py | {trace2:.1f} |",
        f"| lock x seed x episode | {trace3:.1f} |",
        "",
        f"records bitwise equal: {equal}",
    ]
    print("\n".join(lines))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
