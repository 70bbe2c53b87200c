"""The evaluation agent protocol: :class:`Agent`, its five implementations (reference, SAC,
PEARL explore, PEARL online, GrBAL/ReBAL) and the spec each source carries to build its own.

An agent is a method as one episode sees it (reset / act / observe, after PEARL's agent and
Brax's ``Policy``); :func:`run_episode` steps one env with it. The adaptation protocols are
described in docs/architecture.md (Evaluation).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from faultquad.agents.mb.controller import array_hooks
from faultquad.agents.pearl import networks as nets
from faultquad.agents.pearl.replay import transition_to_context
from faultquad.envs import env as fq_env
from faultquad.training.config import config_from_dict

PROTOCOLS: tuple[str, ...] = ("explore", "online")


class EvaluationError(ValueError):
    """A source or option that cannot be evaluated; the message says why."""


@dataclass(frozen=True)
class Protocol:
    """How a context method adapts before / while it is scored (docs/architecture.md)."""

    kind: str = "explore"
    explore_steps: int = 50
    explore_z: str = "mean"  # "mean" (prior mean) or "sample" (z ~ N(0, I))
    explore_policy: str = "deterministic"  # or "stochastic"
    online_context: int = 0  # ring-buffer size; 0 = the agent's training context_size

    def __post_init__(self) -> None:
        if self.kind not in PROTOCOLS:
            raise EvaluationError(f"protocol must be one of {PROTOCOLS}, got {self.kind!r}")
        if self.explore_steps < 1:
            raise EvaluationError(f"explore_steps must be >= 1, got {self.explore_steps}")
        if self.explore_z not in ("mean", "sample"):
            raise EvaluationError(f"explore_z must be 'mean' or 'sample', got {self.explore_z!r}")
        if self.explore_policy not in ("deterministic", "stochastic"):
            raise EvaluationError(
                f"explore_policy must be 'deterministic' or 'stochastic', got "
                f"{self.explore_policy!r}"
            )
        if self.online_context < 0:
            raise EvaluationError(f"online_context must be >= 0, got {self.online_context}")


# --------------------------------------------------------------------------- one episode


def _freeze(keep: jax.Array, old: Any, new: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(keep, a, b), old, new)


def run_episode(
    env: Any,
    state0: fq_env.State,
    n_steps: int,
    act: Callable[..., jax.Array],
    observe: Callable[..., tuple[Any, Any]],
    carry: Any,
    key: jax.Array,
    record_qpos: bool = False,
) -> tuple[dict[str, Any], Any]:
    """One episode of ``n_steps`` control steps from ``state0``, frozen at its first done.

    ``act(carry, state, key) -> action``; after each step ``observe(carry, state, action,
    stepped, valid) -> (carry, out)`` sees the transition (``valid``: the episode was not done
    before this step and the step did not explode). A done episode keeps its last state; an
    exploded step (``info["nan_reset"]``) ends the episode as a fall and keeps the state before
    it. Returns (record, last carry), record = ``{"xy" (T+1, 2), "yaw" (T+1,), "fallen" (T+1,)
    (1 at the step the episode fell or exploded), "nan_reset" (T+1,), "valid" (T,), "out" (T,
    ...) [, "qpos" (T+1, nq)]}``, the first point being ``state0``.
    """

    def body(c, k):
        state, done, pcarry = c
        action = act(pcarry, state, k)
        stepped = env.step(state, action)
        nan = stepped.info["nan_reset"] > 0
        valid = ~done & ~nan
        new_state = _freeze(done | nan, state, stepped)
        fallen = jnp.where(
            done, 0.0, jnp.maximum(stepped.info["terminated"], stepped.info["nan_reset"])
        )
        pcarry, out = observe(pcarry, state, action, stepped, valid)
        rec = {
            "xy": new_state.info["base_pos"][:2],
            "yaw": new_state.info["yaw"],
            "fallen": fallen,
            "nan_reset": jnp.where(done, 0.0, stepped.info["nan_reset"]),
            "valid": valid,
            "out": out,
        }
        if record_qpos:
            rec["qpos"] = new_state.data.qpos
        return (new_state, done | (stepped.done > 0), pcarry), rec

    keys = jax.random.split(key, n_steps)
    (_, _, carry), rec = jax.lax.scan(body, (state0, jnp.bool_(False), carry), keys)
    first = {
        "xy": state0.info["base_pos"][:2],
        "yaw": state0.info["yaw"],
        "fallen": jnp.zeros((), rec["fallen"].dtype),
        "nan_reset": jnp.zeros((), rec["nan_reset"].dtype),
    }
    if record_qpos:
        first["qpos"] = state0.data.qpos
    out = {k: jnp.concatenate([v[None], rec[k]]) for k, v in first.items()}
    out["valid"] = rec["valid"]
    out["out"] = rec["out"]
    return out, carry


# --------------------------------------------------------------------------- the protocol


def _no_init(params: Any, fault: Any, keys: Sequence[jax.Array]) -> tuple[None, dict]:
    return None, {}


def _keep_carry(
    params: Any, carry: Any, state: Any, action: jax.Array, stepped: Any, valid: jax.Array
) -> Any:
    return carry


def _no_extras(params: Any, carry: Any) -> dict[str, jax.Array]:
    return {}


@dataclass(frozen=True)
class Agent:
    """One method as an episode runs it: pure functions of one unbatched env, vmap-safe.

    * ``init(params, fault, keys) -> (carry, extras)`` before the scored episode; ``keys``: its
      three adaptation keys (an exploration episode's reset, its z draw, its steps). The PEARL
      explore agent runs its exploration episode here and infers z.
    * ``act(params, carry, state, key) -> action`` before every step.
    * ``observe(params, carry, state, action, stepped, valid) -> carry`` after every step
      (``valid`` as in :func:`run_episode`).
    * ``finish(params, carry) -> extras`` after the last step.

    The extras of ``init`` and ``finish`` (e.g. ``"z"``) join the episode's record.
    """

    act: Callable[[Any, Any, fq_env.State, jax.Array], jax.Array]
    init: Callable[[Any, Any, Sequence[jax.Array]], tuple[Any, dict[str, jax.Array]]] = _no_init
    observe: Callable[..., Any] = _keep_carry
    finish: Callable[[Any, Any], dict[str, jax.Array]] = _no_extras


class PearlParams(NamedTuple):
    """A PEARL / SAC policy's params: actor, encoder (None at latent size 0) and the fixed
    observation normalisation ``(obs - obs_offset) * obs_scale``."""

    actor: Any
    encoder: Any
    obs_offset: Any
    obs_scale: Any


def _normalize(params: PearlParams, obs: jax.Array) -> jax.Array:
    return (obs - params.obs_offset) * params.obs_scale


def _policy_action(
    networks: nets.PearlNetworks,
    params: PearlParams,
    z: jax.Array | None,
    state: fq_env.State,
    key: jax.Array,
    stochastic: bool = False,
) -> jax.Array:
    obs = _normalize(params, state.obs)
    if stochastic:
        return nets.policy_sample(networks, params.actor, obs, z, key)[0]
    return nets.policy_deterministic(networks, params.actor, obs, z)


def _context_row(
    networks: nets.PearlNetworks,
    params: PearlParams,
    state: fq_env.State,
    action: jax.Array,
    stepped: fq_env.State,
) -> jax.Array:
    nxt = _normalize(params, stepped.info["next_obs"]) if networks.use_next_obs_in_context else None
    return transition_to_context(_normalize(params, state.obs), action, stepped.reward, nxt)


def reference_agent(action_size: int) -> Agent:
    """The reference policy pi_G: a zero residual at every step (no params)."""
    return Agent(act=lambda params, carry, state, key: jnp.zeros(action_size, jnp.float32))


def sac_agent(networks: nets.PearlNetworks) -> Agent:
    """A policy without a context encoder (latent size 0): the deterministic actor."""

    def act(params: PearlParams, carry: Any, state: fq_env.State, key: jax.Array) -> jax.Array:
        return _policy_action(networks, params, None, state, key)

    return Agent(act=act)


def explore_agent(networks: nets.PearlNetworks, env: Any, protocol: Protocol) -> Agent:
    """PEARL, ``explore`` protocol: ``init`` runs an exploration episode of
    ``protocol.explore_steps`` steps from its own reset with the prior z (mean or a draw) and
    the deterministic or stochastic policy; z = the posterior mean of its valid transitions
    (the carry), held by the deterministic policy through the scored episode."""
    latent = networks.latent_size
    stochastic = protocol.explore_policy == "stochastic"

    def init(
        params: PearlParams, fault: Any, keys: Sequence[jax.Array]
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        k_reset, k_z, k_steps = keys
        if protocol.explore_z == "sample":
            z0 = jax.random.normal(k_z, (latent,))
        else:
            z0 = jnp.zeros((latent,))

        def explore_act(carry, state, key):
            return _policy_action(networks, params, z0, state, key, stochastic)

        def explore_observe(carry, state, action, stepped, valid):
            return carry, _context_row(networks, params, state, action, stepped)

        s0 = env.reset(k_reset, fault)
        rec, _ = run_episode(
            env, s0, protocol.explore_steps, explore_act, explore_observe, None, k_steps
        )
        z, _ = nets.infer_posterior(networks, params.encoder, rec["out"], rec["valid"])
        extras = {
            "z": z,
            "explore_transitions": jnp.sum(rec["valid"]),
            "explore_fell": jnp.max(rec["fallen"]),
        }
        return z, extras

    def act(params: PearlParams, z: jax.Array, state: fq_env.State, key: jax.Array) -> jax.Array:
        return _policy_action(networks, params, z, state, key)

    return Agent(act=act, init=init)


def online_agent(networks: nets.PearlNetworks, buffer_size: int) -> Agent:
    """PEARL, ``online`` protocol: before every step z = the posterior mean (product of the
    buffered Gaussians) of the episode's newest ``buffer_size`` valid transitions, each encoded
    once as it enters the ring buffer (the carry: means, variances, mask, write pointer)."""
    latent = networks.latent_size

    def init(params: PearlParams, fault: Any, keys: Sequence[jax.Array]) -> tuple[Any, dict]:
        carry = (
            jnp.zeros((buffer_size, latent)),
            jnp.ones((buffer_size, latent)),
            jnp.zeros((buffer_size,), bool),
            jnp.int32(0),
        )
        return carry, {}

    def act(params: PearlParams, carry: Any, state: fq_env.State, key: jax.Array) -> jax.Array:
        mu_buf, var_buf, mask, _ = carry
        z, _ = nets.product_of_gaussians(mu_buf, var_buf, mask)
        return _policy_action(networks, params, z, state, key)

    def observe(
        params: PearlParams,
        carry: Any,
        state: fq_env.State,
        action: jax.Array,
        stepped: fq_env.State,
        valid: jax.Array,
    ) -> Any:
        mu_buf, var_buf, mask, ptr = carry
        row = _context_row(networks, params, state, action, stepped)
        mu_n, var_n = networks.encoder.apply(params.encoder, row[None])
        mu_buf = jnp.where(valid, mu_buf.at[ptr].set(mu_n[0]), mu_buf)
        var_buf = jnp.where(valid, var_buf.at[ptr].set(var_n[0]), var_buf)
        mask = jnp.where(valid, mask.at[ptr].set(True), mask)
        ptr = jnp.where(valid, (ptr + 1) % buffer_size, ptr)
        return mu_buf, var_buf, mask, ptr

    def finish(params: PearlParams, carry: Any) -> dict[str, jax.Array]:
        return {"z": nets.product_of_gaussians(carry[0], carry[1], carry[2])[0]}

    return Agent(act=act, init=init, observe=observe, finish=finish)


def mb_agent(controller: Any) -> Agent:
    """GrBAL / ReBAL (``train_mb.MBController``; params ``MBParams``): before every step the
    model adapts to the episode's own transitions and the sampling MPC plans on it
    (:func:`faultquad.agents.mb.controller.array_hooks`); no exploration."""
    memory, act_obs, observe_obs = array_hooks(controller)

    def init(params: Any, fault: Any, keys: Sequence[jax.Array]) -> tuple[Any, dict]:
        return memory(), {}

    def act(params: Any, carry: Any, state: fq_env.State, key: jax.Array) -> jax.Array:
        return act_obs(params, carry, state.obs, key)

    def observe(
        params: Any,
        carry: Any,
        state: fq_env.State,
        action: jax.Array,
        stepped: fq_env.State,
        valid: jax.Array,
    ) -> Any:
        return observe_obs(params, carry, state.obs, action, stepped.info["next_obs"], valid)

    return Agent(act=act, init=init, observe=observe)


# --------------------------------------------------------------------------- specs


class AgentSpec:
    """What a source's agent is built from (static; its params travel separately, as arrays).

    ``seed_axes``: the vmap ``in_axes`` of the params over seeds (0: a leading seed axis,
    None: shared by every seed); ``noun``: what one seed slot evaluates ("policy" / "model").
    """

    latent_size: int = 0
    noun: str = "policy"
    seed_axes: Any = 0

    def key(self) -> Hashable:
        """What a compiled sweep depends on besides the arrays passed to it (a run and its
        export give equal keys)."""
        raise NotImplementedError

    def program_key(self, protocol: Protocol) -> Hashable:
        """:meth:`key` and the protocol settings the agent uses."""
        return (self.key(), None, 0)

    def make_agent(self, env: Any, protocol: Protocol) -> Agent:
        """The source's :class:`Agent` under ``protocol`` in ``env``."""
        raise NotImplementedError

    def adaptation(self, protocol: Protocol) -> dict[str, Any]:
        """What adaptation the agent gets, for results.json."""
        raise NotImplementedError


@dataclass(frozen=True)
class ReferenceSpec(AgentSpec):
    """The zero-residual trot generator pi_G (params None)."""

    def key(self) -> Hashable:
        return ("reference",)

    def make_agent(self, env: Any, protocol: Protocol) -> Agent:
        return reference_agent(env.action_size)

    def adaptation(self, protocol: Protocol) -> dict[str, Any]:
        return {"kind": "none", "why": "reference"}


@dataclass(frozen=True)
class PearlSpec(AgentSpec):
    """A PEARL / SAC policy (params :class:`PearlParams`, actor and encoder per seed):
    :func:`sac_agent` at latent size 0, else :func:`explore_agent` or :func:`online_agent`."""

    networks: nets.PearlNetworks
    context_size: int = 100  # training context size: the online buffer's default

    seed_axes = PearlParams(actor=0, encoder=0, obs_offset=None, obs_scale=None)

    @property
    def latent_size(self) -> int:  # type: ignore[override]
        return self.networks.latent_size

    def key(self) -> Hashable:
        n = self.networks
        enc = n.encoder
        return (
            n.obs_size, n.action_size, n.latent_size, n.use_next_obs_in_context,
            tuple(n.actor.hidden_sizes), n.actor.log_std_min, n.actor.log_std_max,
            None if enc is None else (tuple(enc.hidden_sizes), enc.min_var),
        )  # fmt: skip

    def buffer_size(self, protocol: Protocol) -> int:
        """The online protocol's ring-buffer size (0 without a context encoder)."""
        return (protocol.online_context or self.context_size) if self.latent_size > 0 else 0

    def program_key(self, protocol: Protocol) -> Hashable:
        context = self.latent_size > 0
        return (self.key(), protocol if context else None, self.buffer_size(protocol))

    def make_agent(self, env: Any, protocol: Protocol) -> Agent:
        if self.latent_size == 0:
            return sac_agent(self.networks)
        if protocol.kind == "explore":
            return explore_agent(self.networks, env, protocol)
        return online_agent(self.networks, self.buffer_size(protocol))

    def adaptation(self, protocol: Protocol) -> dict[str, Any]:
        if self.latent_size == 0:
            return {"kind": "none", "why": "no context encoder"}
        if protocol.kind == "explore":
            return {
                "kind": "explore",
                "explore_steps": protocol.explore_steps,
                "explore_z": "prior mean" if protocol.explore_z == "mean" else "prior sample",
                "explore_policy": protocol.explore_policy,
                "scored_z": "posterior mean of the exploration transitions",
                "scored_policy": "deterministic",
            }
        return {
            "kind": "online",
            "context_buffer": self.buffer_size(protocol),
            "scored_z": "posterior mean of the episode's newest transitions, updated every step",
            "scored_policy": "deterministic",
        }


@dataclass(frozen=True)
class MBSpec(AgentSpec):
    """A GrBAL / ReBAL controller (params ``MBParams``): method, model and MPC configs and the
    run's env config (the MPC reward's weights); hashable, so it is its own cache key. The
    ``controller`` (built from them unless given, e.g. a run's trainer's) is not compared."""

    method: str  # "grbal" or "rebal"
    model: Any  # GrBALConfig | ReBALConfig
    mpc: Any  # MPCConfig
    env: fq_env.EnvConfig
    controller: Any = field(default=None, compare=False, repr=False)

    noun = "model"

    def __post_init__(self) -> None:
        if self.controller is None:
            object.__setattr__(self, "controller", self._make_controller())

    @staticmethod
    def from_manifest(manifest: dict[str, Any], source: str, controller: Any = None) -> MBSpec:
        """From a ``train_mb.manifest_for`` manifest (a run's or a dynamics-model export's)."""
        from faultquad.agents.mb import train as train_mb
        from faultquad.agents.mb.grbal import GrBALConfig
        from faultquad.agents.mb.mpc import MPCConfig
        from faultquad.agents.mb.rebal import ReBALConfig

        method = manifest.get("method")
        if method not in train_mb.METHODS:
            raise EvaluationError(f"{source}: method {method!r} is not one of {train_mb.METHODS}")
        cls = GrBALConfig if method == "grbal" else ReBALConfig
        return MBSpec(
            method=method,
            model=config_from_dict(cls, manifest.get(method) or {}, source=source, stored=True),
            mpc=config_from_dict(MPCConfig, manifest.get("mpc") or {}, source=source, stored=True),
            env=config_from_dict(
                fq_env.EnvConfig, manifest.get("env") or {}, source=source, stored=True
            ),
            controller=controller,
        )

    def _make_controller(self) -> Any:
        from faultquad.agents.mb import train as train_mb
        from faultquad.agents.mb.grbal import GrBALConfig
        from faultquad.agents.mb.rebal import ReBALConfig

        grbal = self.model if self.method == "grbal" else GrBALConfig()
        rebal = self.model if self.method == "rebal" else ReBALConfig()
        return train_mb.make_mb_controller(self.method, grbal, rebal, self.mpc, self.env)

    def key(self) -> Hashable:
        return ("mb", self)

    def make_agent(self, env: Any, protocol: Protocol) -> Agent:
        return mb_agent(self.controller)

    def info(self) -> dict[str, Any]:
        """Planner and online-adaptation settings, for results.json."""
        m = self.model
        out: dict[str, Any] = {
            "mpc_num_candidates": self.mpc.num_candidates,
            "mpc_horizon": self.mpc.horizon,
            "mpc_cem_iterations": self.mpc.cem_iterations,
            "action_mode": self.env.action.mode,
        }
        if self.method == "grbal":
            out.update(past_m=m.past_m, inner_lr=m.inner_lr, inner_steps=m.inner_steps)
        else:
            out.update(online_mode=m.online_mode, context_len=m.context_len)
        return out

    def adaptation(self, protocol: Protocol) -> dict[str, Any]:
        m = self.model
        if self.method == "grbal":
            how = (
                f"GrBAL: {m.inner_steps} inner SGD step(s) (lr {m.inner_lr}) from the "
                f"meta-trained prior on the last M={m.past_m} transitions, every step"
            )
        elif m.online_mode == "stream":
            how = "ReBAL: recurrent state carried over the episode's transitions"
        else:
            how = (
                f"ReBAL: recurrent state re-read from a zero carry over the last "
                f"{m.context_len} transitions, every step"
            )
        return {
            "kind": "online model adaptation",
            "how": how,
            "exploration": "none (adapts by design)",
            "planner": f"MPC, {self.mpc.num_candidates} candidates x horizon "
            f"{self.mpc.horizon}, {self.mpc.cem_iterations} CEM iterations",
        }
