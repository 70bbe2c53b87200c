"""Env throughput: bare ``mjx.step`` scan vs the full faultquad step, in the same run.

For each ``num_envs``:
  (a) bare: ``jax.vmap`` of a ``lax.scan`` over control steps of ``n_substeps`` ``mjx.step`` calls
      on the same model, constant controls;
  (c) with ``--breakdown``: the vmapped ``FaultQuadEnv.step_unchecked`` alone (locks, generator,
      PD, observation, reward; no NaN handling, no auto-reset), to attribute the cost of (b);
  (b) full: ``VecEnv.step`` (per-env lock model, trot generator, residual actions, PD at every
      physics step, observation, six reward terms, NaN check, auto-reset with a fresh fault drawn
      from ``--locks``, default ``all8``), random policy actions.
Both run ``--steps`` control steps inside one jitted call; the first call (compile) is not timed;
the best of ``--repeats`` timed calls is reported as control steps per second, with the ratio b/a.

    python experiments/bench_env.py --num-envs 256,1024 --steps 50 --out benchmarks_cpu.md
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
from mujoco import mjx

from faultquad.common.cli import comma_ints
from faultquad.envs import env as fq_env
from faultquad.envs import faults


def _bare_fn(env: fq_env.FaultQuadEnv, num_envs: int, steps: int):
    model = env.mjx_model
    data0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs,) + x.shape), env._home_data)
    ctrl = jnp.zeros((num_envs, env.action_size))

    def one(d, u):
        def substep(d, _):
            return mjx.step(model, d.replace(ctrl=u)), None

        def control(d, _):
            return jax.lax.scan(substep, d, None, length=env.n_substeps)[0], None

        return jax.lax.scan(control, d, None, length=steps)[0]

    fn = jax.jit(jax.vmap(one))
    return lambda: fn(data0, ctrl).qpos


def _env_fn(
    env: fq_env.FaultQuadEnv, num_envs: int, steps: int, auto_reset: bool = True,
    locks: str = "all8",
):  # fmt: skip
    """(b) ``VecEnv.step`` or, with ``auto_reset=False``, (c) the vmapped ``step_unchecked``,
    over ``steps`` control steps of random actions from the same batch, its faults drawn from
    ``locks``."""
    vec = fq_env.VecEnv(env, faults.parse_fault_set(locks), num_envs)
    state0 = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    step = vec.step if auto_reset else (lambda s, a: jax.vmap(env.step_unchecked)(s, a)[0])

    @jax.jit
    def run(state, rng):
        def body(s, key):
            a = jax.random.uniform(key, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return step(s, a), None

        return jax.lax.scan(body, state, jax.random.split(rng, steps))[0]

    return lambda: run(state0, jax.random.PRNGKey(1)).obs


def _xla_cost(env: fq_env.FaultQuadEnv, num_envs: int) -> dict[str, tuple[float, float]]:
    """XLA's static estimate (FLOPs, bytes accessed) of ONE control step of (a), (b) and (c):
    deterministic, machine-independent, but a conditional counts both of its branches."""
    vec = fq_env.VecEnv(env, faults.parse_fault_set("all8"), num_envs)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    action = jnp.zeros((num_envs, env.action_size))
    data = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs,) + x.shape), env._home_data)

    def bare(d):
        def one(d):
            def substep(d, _):
                return mjx.step(env.mjx_model, d), None

            return jax.lax.scan(substep, d, None, length=env.n_substeps)[0]

        return jax.vmap(one)(d)

    def cost(fn, *args):
        c = jax.jit(fn).lower(*args).compile().cost_analysis()
        c = c[0] if isinstance(c, list) else c
        return float(c.get("flops", 0.0)), float(c.get("bytes accessed", 0.0))

    return {
        "bare": cost(bare, data),
        "full": cost(vec.step, state, action),
        "step only": cost(lambda s, a: jax.vmap(env.step_unchecked)(s, a)[0], state, action),
    }


def _time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile + warm up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--num-envs", type=comma_ints, default="256,1024", help="comma-separated batch sizes"
    )
    parser.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per measurement")
    parser.add_argument(
        "--breakdown", action="store_true", help="also time the step without auto-reset (c)"
    )
    parser.add_argument(
        "--xla-cost", action="store_true",
        help="also print XLA's FLOP/byte estimates of one control step (per batch size)",
    )  # fmt: skip
    parser.add_argument(
        "--no-timing", action="store_true", help="skip the timed runs (with --xla-cost)"
    )
    parser.add_argument(
        "--locks", default="all8",
        help="fault spec the full step's envs draw their locks from (faults.py syntax)",
    )  # fmt: skip
    parser.add_argument("--out", default=None, help="write the Markdown table to this file")
    args = parser.parse_args(argv)
    try:  # a bad spec fails here, before any compilation
        faults.parse_fault_set(args.locks)
    except faults.FaultSpecError as e:
        parser.error(f"--locks: {e}")
    sizes = args.num_envs
    env = fq_env.FaultQuadEnv()
    device = jax.devices()[0]
    name = getattr(device, "device_kind", device.platform)
    rows = [
        f"device: {name} ({device.platform}), jax {jax.__version__}, {env.n_substeps} physics "
        f"steps per control step, {args.steps} control steps per call, locks drawn from "
        f"{args.locks}",
        "",
        "| num_envs | bare mjx.step (ctrl steps/s) | full faultquad step (ctrl steps/s) "
        "| ratio b/a |" + (" step only (c) | ratio c/a |" if args.breakdown else ""),
        "| ---: | ---: | ---: | ---: |" + (" ---: | ---: |" if args.breakdown else ""),
    ]
    if args.no_timing:
        rows = rows[:1]
    print("\n".join(rows), flush=True)
    for n in [] if args.no_timing else sizes:
        bare = n * args.steps / _time(_bare_fn(env, n, args.steps), args.repeats)
        full = n * args.steps / _time(_env_fn(env, n, args.steps, locks=args.locks), args.repeats)
        row = f"| {n} | {bare:,.0f} | {full:,.0f} | {full / bare:.3f} |"
        if args.breakdown:
            only_fn = _env_fn(env, n, args.steps, auto_reset=False, locks=args.locks)
            only = n * args.steps / _time(only_fn, args.repeats)
            row += f" {only:,.0f} | {only / bare:.3f} |"
        rows.append(row)
        print(row, flush=True)
        _write(args.out, rows)  # after every row: a job cut short keeps what it measured
    if args.xla_cost:
        rows += [
            "",
            "| num_envs | variant | FLOPs / ctrl step | bytes / ctrl step | ratio to bare |",
            "| ---: | --- | ---: | ---: | --- |",
        ]
        for n in sizes:
            c = _xla_cost(env, n)
            for variant, (flops, nbytes) in c.items():
                rf, rb = flops / c["bare"][0], nbytes / c["bare"][1]
                rows.append(
                    f"| {n} | {variant} | {flops:.4g} | {nbytes:.4g} | "
                    f"FLOPs {rf:.3f}, bytes {rb:.3f} |"
                )
                print(rows[-1], flush=True)
            _write(args.out, rows)


def _write(path: str | None, rows: list[str]) -> None:
    if path:
        with open(path, "w") as f:
            f.write("\n".join(rows) + "\n\n")


if __name__ == "__main__":
    main()
