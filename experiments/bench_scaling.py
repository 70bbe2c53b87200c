"""Multi-device scaling of training: env steps/s and gradient steps/s on 1 and N devices.

Weak scaling, in one job: the same per-device work on 1 device and on N devices — ``num_envs``,
``agent.batch_size`` and ``replay_capacity`` are per-device sizes times the device count. For
each device count D the sharded training iteration
(:meth:`faultquad.agents.pearl.train.Trainer.iteration_fn`) is compiled, then timed (best of
``--repeats``):

* collect: a warm-up iteration (random actions, no updates) -> env steps/s
  (``num_envs * env_steps_per_iteration / t``);
* learn: a learning iteration; the gradient part is ``t_learn - t_collect`` ->
  gradient steps/s and gradient samples/s (``grad steps/s * batch_size * tasks``).

Scaling efficiency = (rate_N / rate_1) / N on the throughputs (env steps/s, gradient
samples/s); 1.0 is perfect weak scaling.

    python experiments/bench_scaling.py --devices 1,8 --envs-per-device 128 --out scaling.md
    # CPU smoke test:
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python experiments/bench_scaling.py \\
        --devices 1,4 --envs-per-device 2 --batch-per-device 4 --hidden 16 --steps 2 --grad-steps 2
"""

from __future__ import annotations

import argparse
import time

import jax

from faultquad.agents.pearl import train
from faultquad.agents.pearl.losses import AgentConfig
from faultquad.common.cli import comma_ints


def _best(fn, state, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out, _ = fn(state)
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t0)
    return best


def measure(args: argparse.Namespace, num_devices: int) -> dict[str, float]:
    hidden = (args.hidden,) * 3
    agent = AgentConfig(
        **{k: hidden for k in ("encoder_hidden", "actor_hidden", "critic_hidden", "value_hidden")},
        batch_size=args.batch_per_device * num_devices,
        context_size=args.context_size,
    )
    cfg = train.TrainConfig(
        num_envs=args.envs_per_device * num_devices,
        env_steps_per_iteration=args.steps,
        grad_steps_per_iteration=args.grad_steps,
        replay_capacity=args.capacity_per_device * num_devices,
        num_devices=num_devices,
        tensorboard=False,
        agent=agent,
    )  # the default method (ref_metarl: residual actions, latent 5, train locks)
    trainer = train.Trainer.build(cfg)
    state = trainer.init()
    collect, learn = trainer.iteration_fn(True), trainer.iteration_fn(False)
    t0 = time.perf_counter()
    for _ in range(2):  # compile (twice: the iteration's output layout may differ from init's)
        state, _ = collect(state)
        state, _ = learn(state)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    t_collect = _best(collect, state, args.repeats)
    t_learn = _best(learn, state, args.repeats)
    t_grad = max(t_learn - t_collect, 1e-9)
    grad_rate = args.grad_steps / t_grad
    return {
        "devices": num_devices,
        "num_envs": cfg.num_envs,
        "batch": agent.batch_size,
        "env_steps_per_s": cfg.num_envs * args.steps / t_collect,
        "grad_steps_per_s": grad_rate,
        "grad_samples_per_s": grad_rate * agent.batch_size * trainer.num_tasks,
        "compile_s": compile_s,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--devices", type=comma_ints, default=f"1,{jax.device_count()}",
        help="device counts, e.g. 1,8",
    )  # fmt: skip
    p.add_argument("--envs-per-device", type=int, default=128)
    p.add_argument("--batch-per-device", type=int, default=256)
    p.add_argument("--capacity-per-device", type=int, default=4096)
    p.add_argument("--context-size", type=int, default=100)
    p.add_argument("--hidden", type=int, default=300, help="width of every hidden layer")
    p.add_argument("--steps", type=int, default=25, help="env steps per iteration")
    p.add_argument("--grad-steps", type=int, default=25, help="gradient steps per iteration")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None, help="also write the Markdown table here")
    args = p.parse_args(argv)
    counts = args.devices
    rows = [measure(args, d) for d in counts]
    base = next((r for r in rows if r["devices"] == 1), rows[0])
    lines = [
        f"# Training scaling ({jax.devices()[0].device_kind}, ref_metarl, per device: "
        f"{args.envs_per_device} envs, batch {args.batch_per_device}/task, hidden {args.hidden})",
        "",
        "| devices | envs | batch | env steps/s | eff. | grad steps/s | grad samples/s | eff. "
        "| compile s |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        scale = r["devices"] / base["devices"]
        eff_env = r["env_steps_per_s"] / base["env_steps_per_s"] / scale
        eff_grad = r["grad_samples_per_s"] / base["grad_samples_per_s"] / scale
        lines.append(
            f"| {r['devices']} | {r['num_envs']} | {r['batch']} | {r['env_steps_per_s']:.0f} | "
            f"{eff_env:.2f} | {r['grad_steps_per_s']:.1f} | {r['grad_samples_per_s']:.0f} | "
            f"{eff_grad:.2f} | {r['compile_s']:.0f} |"
        )
    lines += [
        "",
        "eff. = (rate_N / rate_1) / N (weak scaling: same per-device work); gradient time = "
        "learning iteration - collection-only iteration.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
