"""PEARL-style context-encoder SAC (paper §II-C, eq. 11-14; docs/method.md §5).

``networks``: flax modules, posterior maths (eq. 11), tanh-Gaussian policy.
``losses``: critic / value / actor / encoder losses (eq. 12-14) and a jittable ``sgd_step``.
With ``latent_size == 0`` there is no encoder and no z: plain SAC (presets ``ref_sac``,
``noref_sac``).
"""

from faultquad.agents.pearl.losses import (
    AgentConfig,
    TrainingState,
    init_training_state,
    make_networks_from_config,
    sgd_step,
)
from faultquad.agents.pearl.networks import (
    PearlNetworks,
    PearlParams,
    infer_posterior,
    kl_to_standard_normal,
    make_networks,
    policy_deterministic,
    policy_sample,
    product_of_gaussians,
    sample_z,
    tanh_gaussian_log_prob,
)

__all__ = [
    "AgentConfig",
    "PearlNetworks",
    "PearlParams",
    "TrainingState",
    "infer_posterior",
    "init_training_state",
    "kl_to_standard_normal",
    "make_networks",
    "make_networks_from_config",
    "policy_deterministic",
    "policy_sample",
    "product_of_gaussians",
    "sample_z",
    "sgd_step",
    "tanh_gaussian_log_prob",
]
