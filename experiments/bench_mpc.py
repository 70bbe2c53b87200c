"""Planning cost per control step of the GrBAL / ReBAL MPC controllers vs ``num_envs``.

For each method and ``num_envs``, times one jitted batched ``controller.act`` (the adaptation —
GrBAL: one SGD step from the prior on the last M transitions per env; ReBAL: re-reading the
last ``context_len`` transitions with the LSTM — plus random-shooting MPC over
``num_candidates x horizon`` model steps with the env's observation reward), with a full
memory of random transitions and freshly initialised models at the default sizes
(GrBAL MLP 512x512, ReBAL LSTM 256, 1000 candidates, horizon 10 unless overridden). The first
call (compile) is timed separately; the table reports the median and the best of
``--repeats`` calls, in ms per control step for all envs and per env.

    python experiments/bench_mpc.py --num-envs 1,16,64,256 --out bench_mpc.md
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from faultquad.agents.mb import GrBALConfig, MPCConfig, ReBALConfig, init_model_state
from faultquad.agents.mb.dynamics import Transitions
from faultquad.agents.mb.train import ACT_DIM, OBS_DIM, MBParams, make_mb_controller
from faultquad.common.cli import comma_ints
from faultquad.envs import actions
from faultquad.envs import env as fq_env


def _random_transitions(rng: jax.Array, shape: tuple[int, ...]) -> Transitions:
    k1, k2, k3 = jax.random.split(rng, 3)
    s = jax.random.normal(k1, (*shape, OBS_DIM))
    a = jax.random.uniform(k2, (*shape, ACT_DIM), minval=-1, maxval=1)
    return Transitions.make(s, a, s + 0.1 * jax.random.normal(k3, s.shape))


def bench_one(method: str, num_envs: int, mpc: MPCConfig, repeats: int) -> dict[str, float]:
    grbal, rebal = GrBALConfig(), ReBALConfig()
    env_cfg = fq_env.EnvConfig(action=actions.ActionConfig(mode="absolute"))
    ctl = make_mb_controller(method, grbal, rebal, mpc, env_cfg)
    data = _random_transitions(jax.random.key(0), (8, 64))
    model = init_model_state(jax.random.key(1), data, grbal if method == "grbal" else rebal)
    params = MBParams(model.params, model.norm)
    mem = ctl.init(num_envs)
    hist = _random_transitions(jax.random.key(2), (64, num_envs))
    done, valid = jnp.zeros(num_envs), jnp.ones(num_envs)
    for t in range(64):  # fill the memory (more than M / context_len transitions)
        tr = jax.tree.map(lambda x, t=t: x[t], hist)
        mem = ctl.update(params, mem, tr.obs, tr.act, tr.next_obs, done, valid)
    obs = hist.next_obs[-1]
    act = jax.jit(ctl.act)
    t0 = time.perf_counter()
    jax.block_until_ready(act(params, mem, obs, jax.random.key(3)))
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(act(params, mem, obs, jax.random.key(10 + i)))
        times.append(1e3 * (time.perf_counter() - t0))
    med = statistics.median(times)
    return {
        "median_ms": med,
        "best_ms": min(times),
        "per_env_ms": med / num_envs,
        "compile_s": compile_s,
    }


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--num-envs", type=comma_ints, default="1,16,64,256", help="comma-separated batch sizes"
    )
    p.add_argument("--methods", default="grbal,rebal")
    p.add_argument("--num-candidates", type=int, default=MPCConfig.num_candidates)
    p.add_argument("--horizon", type=int, default=MPCConfig.horizon)
    p.add_argument("--cem-iterations", type=int, default=0)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--out", default=None, help="also write the Markdown table to this file")
    args = p.parse_args(argv)
    mpc = MPCConfig(
        num_candidates=args.num_candidates, horizon=args.horizon, cem_iterations=args.cem_iterations
    )
    dev = jax.devices()[0]
    lines = [
        f"MPC planning cost per control step on `{dev.platform}` ({dev.device_kind}); "
        f"{mpc.num_candidates} candidates x horizon {mpc.horizon}, CEM rounds "
        f"{mpc.cem_iterations}; GrBAL MLP {GrBALConfig().hidden}, ReBAL LSTM "
        f"{ReBALConfig().lstm_size} ({ReBALConfig().online_mode}, context "
        f"{ReBALConfig().context_len}); median / best of {args.repeats} calls.",
        "",
        "| method | num_envs | ms/step (median) | ms/step (best) | ms/env/step | compile s |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for method in args.methods.split(","):
        for n in args.num_envs:
            r = bench_one(method, n, mpc, args.repeats)
            lines.append(
                f"| {method} | {n} | {r['median_ms']:.2f} | {r['best_ms']:.2f} | "
                f"{r['per_env_ms']:.3f} | {r['compile_s']:.1f} |"
            )
            print(lines[-1], flush=True)
    table = "\n".join(lines) + "\n"
    print()
    print(table)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(table)
    return table


if __name__ == "__main__":
    main()
