"""Compile and run time of a batched env step and of a tiny training iteration under the XLA CPU
flags the test suite uses (tests/conftest.py), against the default build.

    python experiments/bench_compile_flags.py [--out FILE.md]

Each flag set runs in its own process (XLA reads its flags once), with no compilation cache.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import textwrap

FLAG_SETS = {
    "default": "",
    "no CPU fusion emitters": "--xla_cpu_use_fusion_emitters=false",
    "opt level 0, no expensive LLVM passes": (
        "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    ),
    "the same, no CPU fusion emitters (the tests' flags)": (
        "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
        "--xla_cpu_use_fusion_emitters=false"
    ),
}

CHILD = textwrap.dedent(
    r"""
    import json, time
    import jax, jax.numpy as jnp, numpy as np
    from faultquad.agents.pearl import train
    from faultquad.agents.pearl.losses import AgentConfig
    from faultquad.envs import actions, faults, robot
    from faultquad.envs import env as E

    out = {}
    env = E.FaultQuadEnv(E.EnvConfig(action=actions.ActionConfig(mode="joint")))
    n = 3
    fault = jax.tree.map(lambda *xs: jnp.stack(xs), *[faults.parse_fault("none")[1]] * n)
    state = jax.jit(jax.vmap(env.reset))(
        jax.random.split(jax.random.PRNGKey(0), n), fault, jnp.arange(n, dtype=jnp.int32)
    )
    cmd = jnp.asarray(np.tile(robot.J_INIT, (n, 1)), jnp.float32)
    lowered = jax.jit(jax.vmap(env.step)).lower(state, cmd)
    t = time.perf_counter()
    step = lowered.compile()
    out["env_step_compile_s"] = time.perf_counter() - t
    state = step(state, cmd)
    jax.block_until_ready(state.obs)
    t = time.perf_counter()
    for _ in range(100):
        state = step(state, cmd)
    jax.block_until_ready(state.obs)
    out["env_step_ms"] = (time.perf_counter() - t) * 10.0

    small = AgentConfig(encoder_hidden=(16, 16), actor_hidden=(16, 16), critic_hidden=(16, 16),
                        value_hidden=(16, 16), batch_size=8, context_size=4)
    cfg = train.TrainConfig(num_envs=4, warmup_iterations=0, env_steps_per_iteration=4,
                            grad_steps_per_iteration=2, replay_capacity=64, tensorboard=False,
                            agent=small)
    trainer = train.Trainer.build(cfg)
    ts = trainer.init()
    lowered = trainer.iteration_fn(warmup=False).lower(ts)
    t = time.perf_counter()
    it = lowered.compile()
    out["iteration_compile_s"] = time.perf_counter() - t
    ts, _ = it(ts)
    jax.block_until_ready(ts.iteration)
    t = time.perf_counter()
    for _ in range(5):
        ts, _ = it(ts)
    jax.block_until_ready(ts.iteration)
    out["iteration_ms"] = (time.perf_counter() - t) * 200.0
    print("RESULT " + json.dumps(out))
    """
)


def measure(flags: str) -> dict[str, float]:
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, check=False
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"flags {flags!r} failed:\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT ") :])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="write the table here too")
    args = ap.parse_args()
    import jax

    rows = []
    for name, flags in FLAG_SETS.items():
        r = measure(flags)
        rows.append(
            f"| {name} | {r['env_step_compile_s']:.1f} | {r['env_step_ms']:.1f} "
            f"| {r['iteration_compile_s']:.1f} | {r['iteration_ms']:.0f} |"
        )
        print(rows[-1], flush=True)
    text = "\n".join(
        [
            "# XLA CPU compile flags: compile and run time",
            "",
            f"`python experiments/bench_compile_flags.py` on {platform.machine()}, "
            f"{os.cpu_count()} cores, JAX {jax.__version__}; one process per flag set, no "
            "compilation cache. Env step: `jit(vmap(env.step))` of 3 envs (one 50 Hz control "
            "step); iteration: one learning iteration of a tiny ref_metarl trainer (4 envs, "
            "16-unit networks, 4 env steps, 2 gradient steps).",
            "",
            "| XLA flags | env step compile (s) | env step (ms) | iteration compile (s) "
            "| iteration (ms) |",
            "| --- | --- | --- | --- | --- |",
            *rows,
            "",
        ]
    )
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
