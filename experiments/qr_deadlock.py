"""The smallest program that deadlocks XLA's CPU runtime the way a 2-seed ReBAL init did.

Eight orthogonal 64 x 64 draws (one QR each, like the recurrent kernels of an LSTM's init) in
one jitted function of a batch of keys, called 50 times; each arm runs in a fresh process with
a time limit, and one that runs out of time counts as hung. On the 2-core development CPU the
`vmap` arm hung every time, the others never, nor eight vmapped Cholesky factorizations (the
kernel of MJX's solver) (docs/training.md, "A 2-seed ReBAL run hung on the CPU").
Usage: ``python experiments/qr_deadlock.py [--tries 3] [--timeout-s 60]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

# arm: (how the draws meet the keys, number of draws, number of keys); "cholesky" draws a
# Cholesky factor of a random positive-definite 64 x 64 matrix instead of an orthogonal one
ARMS = {
    "vmap, 8 draws, 2 keys": ("vmap", 8, 2),
    "python loop over the keys": ("loop", 8, 2),
    "lax.map over the keys": ("map", 8, 2),
    "vmap, 1 draw, 2 keys": ("vmap", 1, 2),
    "vmap, 8 draws, 1 key": ("vmap", 8, 1),
    "vmap, 8 Cholesky factors, 2 keys": ("cholesky", 8, 2),
}
CALLS = 50


def run_arm(mode: str, num_draws: int, num_keys: int) -> None:
    """Build the arm's jitted function and call it ``CALLS`` times (in this process)."""
    import jax
    import jax.numpy as jnp

    orthogonal = jax.nn.initializers.orthogonal()

    def draw(key: jax.Array) -> jax.Array:
        if mode != "cholesky":
            return orthogonal(key, (64, 64))
        a = jax.random.normal(key, (64, 64))
        return jnp.linalg.cholesky(a @ a.T + 64.0 * jnp.eye(64))

    def draws(key: jax.Array) -> list[jax.Array]:
        return [draw(k) for k in jax.random.split(key, num_draws)]

    if mode in ("vmap", "cholesky"):
        fn = jax.vmap(draws)
    elif mode == "map":
        fn = lambda keys: jax.lax.map(draws, keys)  # noqa: E731
    else:
        fn = lambda keys: [jnp.stack(x) for x in zip(*map(draws, keys), strict=True)]  # noqa: E731
    fn = jax.jit(fn)
    for i in range(CALLS):
        jax.block_until_ready(fn(jax.random.split(jax.random.key(i), num_keys)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=3, help="fresh processes per arm")
    parser.add_argument("--timeout-s", type=float, default=60.0, help="time limit per process")
    parser.add_argument("--arm", nargs=3, metavar=("MODE", "DRAWS", "KEYS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.arm:
        run_arm(args.arm[0], int(args.arm[1]), int(args.arm[2]))
        return 0
    if args.tries < 1 or not args.timeout_s > 0:
        parser.error(f"need --tries >= 1 and --timeout-s > 0, got {args.tries}, {args.timeout_s}")
    for name, (mode, num_draws, num_keys) in ARMS.items():
        cmd = [sys.executable, __file__, "--arm", mode, str(num_draws), str(num_keys)]
        hung = 0
        for _ in range(args.tries):
            try:
                subprocess.run(cmd, check=True, timeout=args.timeout_s, capture_output=True)
            except subprocess.TimeoutExpired:
                hung += 1
        print(f"{name}: hung in {hung} of {args.tries} processes ({CALLS} calls each)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
