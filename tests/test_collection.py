"""Collection with ``collection="explore"``: per-episode exploration windows and held latents.

One tiny config with 10-step episodes (0.2 s) and 3-step exploration windows; warm-up
iterations (uniform random actions, no parameter updates) so the encoder is fixed and the
posterior sums can be checked against a direct product of Gaussians.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from tiny_configs import tiny_train_config

from faultquad.agents.pearl import networks as nets
from faultquad.agents.pearl import train
from faultquad.agents.pearl.replay import transition_to_context
from faultquad.envs import env as fq_env
from faultquad.envs.layout import OBS_SLICES
from faultquad.training.config import config_from_dict, config_to_dict

_VELOCITY_PARTS = ("base_lin_vel", "base_ang_vel", "joint_vel")

W = 3


def _history(tmp_path, collection: str, iterations: int = 12):
    """States after each of ``iterations`` warm-up iterations (4 steps each, 4 envs, 10-step
    episodes)."""
    cfg = tiny_train_config(
        tmp_path,
        env=fq_env.EnvConfig(episode_length_s=0.2),
        explore_steps=W,
        context_windows=8,
        collection=collection,
        replay_capacity=256,  # > 12 x 4 x 4 transitions: the replay never wraps, so every
    )  # stored window's rows are still in it
    trainer = train.Trainer.build(cfg)
    fn = trainer.iteration_fn(warmup=True)
    states = [trainer.init()]
    for _ in range(iterations):
        states.append(fn(states[-1])[0])
    return trainer, [jax.tree.map(lambda x: np.asarray(x[0]), s) for s in states]


@pytest.fixture(scope="module")
def history(tmp_path_factory):
    return _history(tmp_path_factory.mktemp("runs"), "explore")


def _rows(tr, n=None):
    return [tr.obs[i] for i in range(tr.obs.shape[0] if n is None else n)]


@pytest.mark.slow
def test_windows_are_the_first_transitions_of_one_episode(history):
    """A stored full window chains (s'_i = s_{i+1}), starts at a reset pose (zero velocities)
    and its rows are transitions of the same task's replay."""
    _, states = history
    s = states[-1]
    size = s.windows.size
    assert size.sum() >= 8  # 12 iterations x 4 envs x 4 steps / 10-step episodes
    checked = 0
    for t in range(size.shape[0]):
        replay_obs = s.replay.data.obs[t, : s.replay.size[t]]
        for slot in range(size[t]):
            length = int(s.windows.data.length[t, slot])
            tr = jax.tree.map(lambda x, t=t, slot=slot: x[t, slot], s.windows.data.transitions)
            assert 1 <= length <= W
            vel = np.concatenate([tr.obs[0][OBS_SLICES[k]] for k in _VELOCITY_PARTS])
            np.testing.assert_allclose(vel, 0.0, atol=1e-6)  # episode start: at rest
            for i in range(length - 1):
                np.testing.assert_array_equal(tr.next_obs[i], tr.obs[i + 1])
            for row in _rows(tr, length):
                assert np.any(np.all(replay_obs == row, axis=1))
            checked += length == W
    assert checked >= 4


@pytest.mark.slow
def test_latent_held_within_an_episode_and_switched_after_the_window(history):
    """Between two iterations of one episode z changes exactly when the step count crosses the
    window's end; the posterior sums equal the product of Gaussians of the env's window."""
    trainer, states = history
    switched = held = 0
    for a, b in zip(states[:-1], states[1:], strict=True):
        ka, kb = a.env_state.info["step"], b.env_state.info["step"]
        same_episode = kb == ka + 4
        for e in np.flatnonzero(same_episode):
            changed = not np.array_equal(a.latents.z[e], b.latents.z[e])
            assert changed == (ka[e] < W <= kb[e]), (ka[e], kb[e])
            switched += changed
            held += not changed
    assert switched >= 2 and held >= 2
    s = states[-1]
    params = s.agent.params.encoder
    for e in np.flatnonzero(s.env_state.info["step"] >= W):
        tr = jax.tree.map(lambda x, e=e: x[e], s.latents.window)
        ctx = transition_to_context(tr.obs, tr.action, tr.reward, tr.next_obs)
        mu_n, var_n = trainer.networks.encoder.apply(params, ctx)
        np.testing.assert_allclose(s.latents.precision[e], np.sum(1 / var_n, 0), rtol=1e-5)
        np.testing.assert_allclose(s.latents.weighted_mu[e], np.sum(mu_n / var_n, 0), rtol=1e-4)
        mu, var = nets.product_of_gaussians(mu_n, var_n)
        assert np.all(np.isfinite(mu)) and np.all(var > 0)


@pytest.mark.slow
def test_learning_iteration_trains_the_encoder_on_windows(history):
    """A learning iteration on the window buffer changes the encoder and reports a finite KL."""
    trainer, states = history
    state = jax.tree.map(lambda x: x[None], states[-1])
    new, metrics = trainer.iteration_fn(warmup=False)(state)
    before = jax.tree.leaves(state.agent.params.encoder)
    after = jax.tree.leaves(new.agent.params.encoder)
    assert any(not np.array_equal(x, y) for x, y in zip(before, after, strict=True))
    assert np.isfinite(float(metrics["kl"][0])) and float(metrics["kl"][0]) > 0


@pytest.mark.slow
def test_episode_collection_holds_z_between_resets(tmp_path):
    """collection=episode: z changes only where an episode ended (a new draw at the reset),
    never inside an episode; no windows are kept."""
    _, states = _history(tmp_path, "episode", iterations=8)
    inside = across = 0
    for a, b in zip(states[:-1], states[1:], strict=True):
        ka, kb = a.env_state.info["step"], b.env_state.info["step"]
        for e in range(len(ka)):
            changed = not np.array_equal(a.latents.z[e], b.latents.z[e])
            if kb[e] == ka[e] + 4:
                assert not changed
                inside += 1
            else:  # the episode ended inside this iteration
                assert changed
                across += 1
    assert inside >= 4 and across >= 4
    assert states[-1].windows.size.sum() == 0


def test_stored_runs_keep_the_per_iteration_collection():
    """Runs stored before the collection modes existed load as ``iteration``."""
    old = config_to_dict(train.TrainConfig())
    del old["collection"]
    assert config_from_dict(train.TrainConfig, old, stored=True).collection == "iteration"
    assert train.TrainConfig().collection == "explore"
    with pytest.raises(ValueError, match="explore_steps"):
        train.TrainConfig(explore_steps=250)
