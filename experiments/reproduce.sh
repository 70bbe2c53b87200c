#!/usr/bin/env bash
# The method's experiments (docs/training.md) as GPU jobs of at most 10 minutes each.
#
# Each JOB is one GPU call (carry .whl, see experiments/gpu_job.sh); it trains what it names,
# evaluates it with the common sweep (none + the 8 single locks, every trained seed x 32
# episodes, the default explore protocol) and packs everything into $OUT/job.tar.gz. Land each
# job's tarball as results/<folder>/<JOB>/ (tables, curves, small exports; never checkpoints;
# experiments/land_job.py gzips the logs, --keep-trajectories for Fig. 2), then merge on any CPU:
#
#   bash experiments/reproduce.sh ref_metarl        # on the GPU machine, one job per call
#   python experiments/land_job.py job.tar.gz results/jobs_matrix/ref_metarl --keep-trajectories
#   python experiments/merge_results.py results/jobs_matrix --out results/matrix \
#     --paper docs/paper_table3.csv \
#     --snapshots results/jobs_matrix/ref_metarl/export_ref_metarl   # + fig4 (HL_hip)
#
# Jobs:
#   ref_metarl ref_sac noref_sac noref_metarl   SEEDS vmapped seeds (default 5 for all four:
#                                               an iteration's cost grows with the count,
#                                               docs/training.md "Equal budgets") x 2048
#                                               envs, TRAIN_S seconds of training (default
#                                               300, compilation included; ref_sac and
#                                               noref_sac with --meta-batch 4),
#                                               export of every seed, eval (extra TRAIN_FLAGS
#                                               pass through, e.g. --env.reward.heading 0
#                                               --env.reward.pose 0 --env.reward.heading-abs 0:
#                                               the paper's six reward terms only)
#   ref_sac_train                               Ref+SAC trained on the front-leg locks only (the
#                                               training set of ref_metarl): what the context adds
#   mb                                          GrBAL and ReBAL (experiments/configs/gpu_*.toml,
#                                               SEEDS (3) vmapped seeds, MB_TRAIN_S seconds
#                                               each, default 90), eval, planning cost
#                                               (bench_mpc.py)
#   grbal rebal                                 one baseline at the PEARL/SAC jobs' budget:
#                                               SEEDS (3) vmapped models, TRAIN_S (300) seconds
#                                               of training (compilation included; the
#                                               config's iteration count lifted so the time
#                                               ends it), the dynamics-model export of every
#                                               model (packed before the sweep starts: a job
#                                               cut short by the 10 minutes keeps them; on
#                                               the same warm machine GPU_SEEDS=3 bash
#                                               experiments/gpu_job.sh eval:JOB runs the sweep
#                                               alone from /tmp/runs), eval
#   reference                                   the generator alone: eval + reference table
#   ab NAME                                     one A/B arm of ref_metarl (results/ab_hindhip/):
#                                               SEEDS (5) x 2048 envs, ITERATIONS (730) training
#                                               iterations (equal env and gradient steps on any
#                                               card; 400 s wall-clock cap), TRAIN_FLAGS = the
#                                               arm's one change, the export of every
#                                               seed (EXPORT_SEEDS: how many; side by side
#                                               on the CPU, 5 in about 20 s; for the CPU
#                                               diagnoses), eval of the run;
#                                               e.g. TRAIN_FLAGS="--env.reward.heading 0
#                                               --env.reward.pose 0 --env.reward.heading-abs 0"
#                                               ... ab six_terms (the paper's six terms alone;
#                                               pose 0 = the arms before pose became 0.3,
#                                               heading-abs 0 the arms before it became 0.5;
#                                               --env.yaw-torque-max 0
#                                               --yaw-torque-ramp 0,0 = the arms before the
#                                               ramped yaw torque); TRAIN_FLAGS="--seed 1"
#                                               gives 5 more independent seeds (join them
#                                               with seed_table.py --join);
#                                               TRAIN_CAP_S (400): the wall-clock cap;
#                                               EXPORT_AT=STEP: checkpoints every STEP
#                                               iterations, and every seed's checkpoint
#                                               STEP exported too (export_NAME_itSTEP...);
#                                               SWEEP=cpu: no sweep on the GPU (the
#                                               exports swept on a CPU: sweep_exports.py)
#   ttb [NAME]                                  time to the bar: the ab arm's training with a
#                                               checkpoint every CHECKPOINT_EVERY (73)
#                                               iterations, every checkpoint evaluated on
#                                               EVAL_LOCKS (none,train) with EVAL_EPISODES
#                                               (16, to fit the job in 10 min), the first at the
#                                               bar per seed and its wall-clock
#                                               (time_to_bar.md), and the export of
#                                               seed 0 (EXPORT_SEEDS: how many) for the CPU
#                                               diagnoses (lock_angle_sweep.py, ...)
#   det                                         one ref_metarl run (1 seed, the GPU config,
#                                               ITERATIONS (30) iterations) twice from one
#                                               snapshot on one card: det_a and det_b, to
#                                               compare with experiments/run_divergence.py
#                                               (DETERMINISTIC=1: with XLA's deterministic ops)
set -euo pipefail
cd "$(dirname "$0")/.."
job=${1:?usage: reproduce.sh JOB (ref_metarl ref_sac ref_sac_train noref_sac noref_metarl mb grbal rebal reference ab NAME ttb [NAME] det)}
case $job in
  ref_metarl|ref_sac|noref_sac|noref_metarl)
    # the all-8 methods draw 4 of their 8 tasks per gradient step: the front-lock methods'
    # 4 x 256 transitions per step, so equal seconds give equal gradient steps
    # (docs/training.md, "Equal budgets")
    tasks=""; [[ $job == ref_sac || $job == noref_sac ]] && tasks="--meta-batch 4"
    GPU_SEEDS=${SEEDS:-5} \
      TRAIN_FLAGS="--num-envs 2048 --replay-capacity 100000 $tasks ${TRAIN_FLAGS:-}" \
      bash experiments/gpu_job.sh \
      "train:$job:${TRAIN_S:-300}" "export:$job" "eval:$job" ;;
  ref_sac_train)
    GPU_SEEDS=${SEEDS:-5} EVAL_NAMES=ref_sac_train \
      TRAIN_FLAGS="--num-envs 2048 --replay-capacity 100000 --train-locks train ${TRAIN_FLAGS:-}" \
      bash experiments/gpu_job.sh \
      "train:ref_sac:${TRAIN_S:-300}:ref_sac_train" "export:ref_sac_train" "eval:ref_sac_train" ;;
  mb)
    GPU_SEEDS=${SEEDS:-3} bash experiments/gpu_job.sh "train:grbal:${MB_TRAIN_S:-90}" \
      "train:rebal:${MB_TRAIN_S:-90}" eval:grbal,rebal mpc ;;
  grbal|rebal)
    GPU_SEEDS=${SEEDS:-3} TRAIN_FLAGS="--iterations 100000 ${TRAIN_FLAGS:-}" \
      bash experiments/gpu_job.sh "train:$job:${TRAIN_S:-300}" "export:$job" "eval:$job" ;;
  reference)
    bash experiments/gpu_job.sh eval:reference reference ;;
  ab)
    name=ref_metarl_${2:?usage: reproduce.sh ab NAME (the arm, e.g. baseline or pose02)}
    steps=("train:ref_metarl:${TRAIN_CAP_S:-400}:$name" "export:$name")
    ckpt=""
    if [[ -n ${EXPORT_AT:-} ]]; then
      ckpt="--checkpoint-every $EXPORT_AT"; steps+=("export:$name@$EXPORT_AT")
    fi
    case ${SWEEP:-gpu} in
      gpu) steps+=("eval:$name") ;;
      cpu) ;;
      *) echo "SWEEP=$SWEEP: expected gpu or cpu" >&2; exit 2 ;;
    esac
    GPU_SEEDS=${SEEDS:-5} EVAL_NAMES=$name TRAIN_FLAGS="--num-envs 2048 --replay-capacity \
100000 --iterations ${ITERATIONS:-730} $ckpt ${TRAIN_FLAGS:-}" \
      EXPORT_SEEDS=${EXPORT_SEEDS:-${SEEDS:-5}} bash experiments/gpu_job.sh "${steps[@]}" ;;
  ttb)
    name=ref_metarl_${2:-ttb}
    GPU_SEEDS=${SEEDS:-5} EVAL_NAMES=$name EVAL_LOCKS=${EVAL_LOCKS:-none,train} \
      EVAL_EPISODES=${EVAL_EPISODES:-16} EVAL_FLAGS="--checkpoints all" \
      TRAIN_FLAGS="--num-envs 2048 --replay-capacity 100000 \
--iterations ${ITERATIONS:-730} --checkpoint-every ${CHECKPOINT_EVERY:-73} --keep-checkpoints 11 \
${TRAIN_FLAGS:-}" EXPORT_SEEDS=${EXPORT_SEEDS:-1} bash experiments/gpu_job.sh \
      "train:ref_metarl:400:$name" "export:$name" "eval:$name" "ttb:$name" ;;
  det)
    GPU_SEEDS=1 TRAIN_FLAGS="--iterations ${ITERATIONS:-30} ${TRAIN_FLAGS:-}" \
      bash experiments/gpu_job.sh train:ref_metarl:0:det_a train:ref_metarl:0:det_b ;;
  *) echo "unknown job $job"; exit 2 ;;
esac
