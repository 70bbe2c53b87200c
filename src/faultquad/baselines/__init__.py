"""GrBAL / ReBAL baselines (Nagabandi et al. 2019): learned dynamics models + sampling MPC."""

from faultquad.baselines.agent import (
    Controller,
    fit_iteration,
    grbal_act,
    init_model_state,
    make_grbal_controller,
    make_rebal_controller,
    rebal_act,
    trajectories_from_time_major,
)
from faultquad.baselines.dynamics import (
    DynamicsMLP,
    Normalizer,
    Trajectories,
    Transitions,
    compute_normalizer,
    dynamics_loss,
    init_dynamics,
    predict_next,
    rollout,
    rollout_fn,
    sample_segments,
)
from faultquad.baselines.grbal import (
    GrBALConfig,
    GrBALState,
    adapt_online,
    grbal_fit_iteration,
    history_clear,
    history_init,
    history_push,
    init_grbal_state,
    inner_adapt,
    meta_loss,
    meta_train_step,
)
from faultquad.baselines.mpc import (
    MPCConfig,
    RewardWeights,
    default_reward_from_obs,
    obs_reward,
    plan,
    plan_batched,
    reward_terms,
    score_sequences,
)
from faultquad.baselines.rebal import (
    ReBALConfig,
    ReBALState,
    init_rebal_state,
    rebal_fit_iteration,
    rebal_predict,
    rebal_read_history,
    rebal_reset_state,
    rebal_reset_where,
    rebal_step,
    rebal_train_step,
    rebal_update_state,
    sequence_losses,
)

__all__ = [
    "Controller", "DynamicsMLP", "GrBALConfig", "GrBALState", "MPCConfig", "Normalizer",
    "ReBALConfig", "ReBALState", "RewardWeights", "Trajectories", "Transitions",
    "adapt_online", "compute_normalizer", "default_reward_from_obs", "dynamics_loss",
    "fit_iteration", "grbal_act", "grbal_fit_iteration", "history_clear", "history_init",
    "history_push", "init_dynamics", "init_grbal_state", "init_model_state", "init_rebal_state",
    "inner_adapt", "make_grbal_controller", "make_rebal_controller", "meta_loss",
    "meta_train_step", "obs_reward", "plan", "plan_batched", "predict_next", "rebal_act",
    "rebal_fit_iteration", "rebal_predict", "rebal_read_history", "rebal_reset_state",
    "rebal_reset_where", "rebal_step", "rebal_train_step", "rebal_update_state",
    "reward_terms", "rollout", "rollout_fn", "sample_segments", "score_sequences",
    "sequence_losses", "trajectories_from_time_major",
]
