"""A stand-in for ``faultquad.agents.pearl.train.Trainer`` whose iteration is a trivial jitted
function (plus a short sleep), so tests can run the real training CLI, run directory, lock,
checkpoints and signal handling in a subprocess in seconds instead of compiling the MJX env.

``python tests/stub_trainer.py ARGS...`` runs ``faultquad.train.main(ARGS)`` (the CLI) with the
stub installed in the PEARL trainer it calls, ``faultquad.agents.pearl.train``."""

from __future__ import annotations

import functools
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

SLEEP_S = 0.05  # per iteration: a signal sent mid-run lands inside the loop


@struct.dataclass
class StubState:
    x: jax.Array  # (num_seeds, 3)
    iteration: jax.Array  # int32
    env_steps: jax.Array  # int32


class _Iteration:
    """A jitted iteration (``lower`` for the ahead-of-time compile) that sleeps when called."""

    def __init__(self, warmup: bool) -> None:
        def one(s: StubState) -> tuple[StubState, dict[str, jax.Array]]:
            x = s.x + (0.5 if warmup else 1.0)
            new = s.replace(x=x, iteration=s.iteration + 1, env_steps=s.env_steps + 16)
            return new, {"episode_return": jnp.mean(x, axis=-1)}

        self._fn = jax.jit(one)

    def lower(self, *args: Any) -> Any:
        return self._fn.lower(*args)

    def __call__(self, state: StubState) -> tuple[StubState, dict[str, jax.Array]]:
        time.sleep(SLEEP_S)
        return self._fn(state)


class StubTrainer:
    """What ``faultquad.agents.pearl.train.train`` uses of a Trainer."""

    num_devices = 1

    def __init__(self, config: Any) -> None:
        self.config = config

    def init(self) -> StubState:
        n = self.config.num_seeds
        return StubState(x=jnp.zeros((n, 3)), iteration=jnp.int32(0), env_steps=jnp.int32(0))

    def place(self, state: StubState) -> StubState:
        return state

    @functools.cache  # noqa: B019 - one per trainer, as the real one
    def iteration_fn(self, warmup: bool) -> _Iteration:
        return _Iteration(warmup)


def install(train_module: Any) -> None:
    """Make ``train_module.Trainer.build`` return a :class:`StubTrainer`."""
    train_module.Trainer.build = staticmethod(StubTrainer)


if __name__ == "__main__":
    from faultquad import train as train_cli
    from faultquad.agents.pearl import train

    install(train)
    sys.exit(train_cli.main(sys.argv[1:]))
