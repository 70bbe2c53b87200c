"""The tiny training config shared by the trainer and evaluation tests (fast on a 2-core CPU)."""

from __future__ import annotations

from typing import Any

from faultquad.agents.pearl import train
from faultquad.agents.pearl.losses import AgentConfig

TINY_AGENT = AgentConfig(
    encoder_hidden=(16, 16),
    actor_hidden=(16, 16),
    critic_hidden=(16, 16),
    value_hidden=(16, 16),
    batch_size=8,
    context_size=4,
)


def tiny_train_config(run_root: Any, **overrides: Any) -> train.TrainConfig:
    """A ref_metarl TrainConfig of 4 envs and 16-unit networks writing under ``run_root``."""
    base: dict[str, Any] = dict(
        num_envs=4,
        iterations=3,
        env_steps_per_iteration=4,
        grad_steps_per_iteration=2,
        warmup_iterations=1,
        critic_warmup_iterations=0,  # the actor learns from the first update on
        replay_capacity=64,
        explore_steps=3,
        context_windows=4,
        checkpoint_every=1,
        keep_checkpoints=3,
        run_root=str(run_root),
        tensorboard=False,
        agent=TINY_AGENT,
    )
    base.update(overrides)
    return train.TrainConfig(**base)
