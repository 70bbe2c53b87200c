"""Issue 3 evidence: the reference generator alone (zero residual) walks the robot forward.

Runs the pure trot reference pi_G (``residual`` action mode, zero action) in the MJX env for
``--episodes`` episodes per condition — the healthy robot and each of the 8 hip/knee locks
(``faults.ALL8_LOCKS``) — and prints a Markdown table of the Table III criteria per condition
(mean ± std over episodes): x-distance (m), cos θ, mean |yaw| (rad), fall rate.

All conditions and episodes form one batch: ``jax.vmap`` over (episode rng, fault) of a
``lax.scan`` over control steps calling ``FaultQuadEnv.step`` directly (no VecEnv, so no
auto-reset). Each episode is frozen at its first ``done`` (the state and the recorded base
position / yaw stay at that step's values), so a fall never lets a fresh episode pollute the
metrics. The trajectory includes the reset pose as its first point.

    python experiments/reference_gait.py --episodes 8 --seed 0 --out results/reference_gait.md

Bar (issue 3), healthy robot: x-distance >= 1.5 m over 5 s at v_d = 0.5 m/s (ideal 2.5 m),
cos θ >= 0.95, no fall.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from faultquad import env as fq_env
from faultquad import faults, metrics

CONDITIONS: tuple[str, ...] = ("none",) + faults.ALL8_LOCKS


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=8, help="episodes per condition")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (initial joint noise)")
    p.add_argument("--episode-length", type=float, default=5.0, help="episode length (s)")
    p.add_argument("--out", type=str, default=None, help="write the Markdown table here")
    p.add_argument(
        "--conditions",
        type=str,
        default=",".join(CONDITIONS),
        help="comma-separated fault specs ('none' = healthy)",
    )
    return p.parse_args(argv)


def make_rollout(env: fq_env.FaultQuadEnv, n_steps: int):
    """(rng, fault) -> (xy (T+1, 2), yaw (T+1,), fallen (T+1,)) for one frozen-at-done episode."""

    def rollout(rng, fault):
        s0 = env.reset(rng, fault)
        zero_action = jnp.zeros(env.action_size, jnp.float32)

        def body(carry, _):
            state, done = carry
            stepped = env.step(state, zero_action)
            # Freeze an episode once it is done: keep the state of its last step.
            state = jax.tree.map(lambda old, new: jnp.where(done, old, new), state, stepped)
            fallen = jnp.where(
                done,
                0.0,
                jnp.maximum(stepped.info["terminated"], stepped.info["nan_reset"]),
            )
            done = done | (stepped.done > 0)
            rec = (state.info["base_pos"][:2], state.info["yaw"], fallen)
            return (state, done), rec

        _, (xy, yaw, fallen) = jax.lax.scan(body, (s0, jnp.bool_(False)), None, length=n_steps)
        xy = jnp.concatenate([s0.info["base_pos"][None, :2], xy])
        yaw = jnp.concatenate([s0.info["yaw"][None], yaw])
        fallen = jnp.concatenate([jnp.zeros((1,), fallen.dtype), fallen])
        return xy, yaw, fallen

    return rollout


def markdown_table(names, stats, episodes: int) -> str:
    cols = [
        ("x_distance", "x-distance (m) ↑", 3),
        ("cos_theta", "cos θ ↑", 4),
        ("yaw", "mean abs yaw (rad) ↓", 3),
        ("fall_rate", "fall rate ↓", 2),
    ]
    lines = [
        "| condition | " + " | ".join(c[1] for c in cols) + " |",
        "| --- | " + " | ".join("---" for _ in cols) + " |",
    ]
    for name in names:
        cells = []
        for key, _, dec in cols:
            st = stats[name][key]
            cells.append(f"{st.mean:.{dec}f} ± {st.std:.{dec}f}")
        label = "healthy" if name == "none" else name
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"mean ± std over {episodes} episodes per condition (population std).")
    return "\n".join(lines) + "\n"


def main(argv=None) -> str:
    args = parse_args(argv)
    t0 = time.time()
    cfg = fq_env.EnvConfig(episode_length_s=args.episode_length)
    env = fq_env.FaultQuadEnv(cfg)
    n_steps = env.episode_steps
    duration = n_steps * cfg.ctrl_dt

    names, fault_list = [], []
    for spec in args.conditions.split(","):
        name, fault = faults.parse_fault(spec)
        names.append(name)
        fault_list.append(fault)
    n_cond, n_ep = len(names), args.episodes
    # (n_cond * n_ep,) batch: condition-major.
    batch_faults = jax.tree.map(lambda *xs: jnp.repeat(jnp.stack(xs), n_ep, axis=0), *fault_list)
    rngs = jax.random.split(jax.random.PRNGKey(args.seed), n_cond * n_ep)

    run = jax.jit(jax.vmap(make_rollout(env, n_steps)))
    xy, yaw, fallen = (np.asarray(a) for a in jax.block_until_ready(run(rngs, batch_faults)))
    t_run = time.time() - t0

    per_ep = metrics.episode_metrics(xy, yaw, fallen, v_d=cfg.target_velocity, duration=duration)
    stats = {}
    for c, name in enumerate(names):
        sl = slice(c * n_ep, (c + 1) * n_ep)
        # 1-D input: one value per episode -> mean ± std over episodes.
        stats[name] = {k: metrics.summarize_values(v[sl]) for k, v in per_ep.items()}

    table = markdown_table(names, stats, n_ep)
    header = (
        f"Reference generator alone (zero residual), {duration:g} s episodes, "
        f"v_d = {cfg.target_velocity} m/s, seed {args.seed}; wall time {t_run:.0f} s "
        f"(incl. compile) on {jax.devices()[0].platform}.\n\n"
    )
    text = header + table
    print(text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    return text


if __name__ == "__main__":
    main()
