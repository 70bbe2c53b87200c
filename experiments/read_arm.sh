#!/usr/bin/env bash
# Read one landed A/B arm of the recipe (reproduce.sh ab NAME) against the recipe's seeds on the
# same card model, on any CPU in well under a minute (the slow per-seed probes are separate):
#
#   bash experiments/read_arm.sh results/ab_hindhip/jobs/ref_metarl_initstd15_abs05_0 \
#     results/ab_hindhip/initstd15
#
# Further JOB_DIRs after OUT_DIR are the same arm from other root keys (e.g. ..._0 then ..._1):
# their seeds join the first's, in that order, as one arm named after the first job without its
# trailing _K (ref_metarl_it1000_0 + ref_metarl_it1000_1 -> it1000); all must be on one card.
# BASE (default: from the first job's gpu.txt) picks the recipe's seeds on that card:
#   h100  abs05_h100, abs05_h100_seed1, abs05_h100_seed2 (15 seeds, root keys 0, 1, 2)
#   h200  heading_abs05, heading_abs05_seed1 (10 seeds, root keys 0, 1)
# JOBS (default results/ab_hindhip/jobs) is the folder holding them. Writes into OUT_DIR:
#   versus_recipe.md       seed_table.py: every seed's cells, the arm minus the recipe per lock
#   ordering.md            ordering.py: lock groups, at_bar, the config settings that differ
#   curves.md / curves_*.png   curve_ab.py: training return at equal wall-clock, take-off
#   seeds_vs_training.md   seed_training_vs_bar.py: each seed's misses beside its curve
#   seed_curves.md / .png  seed_curves.py: the arm's per-seed training metrics (return, falls,
#                          α, entropy, log-std, TD error, |action|) early on, by take-off
#   itN_versus_newest.md   for each eval_itN (sweep_exports.py --step N) that every job of the
#                          arm holds: seed_table.py --paired, the same seeds at iteration N
#                          against their newest
set -euo pipefail
cd "$(dirname "$0")/.."
usage="usage: read_arm.sh JOB_DIR OUT_DIR [JOB_DIR ...] (BASE=h100|h200 JOBS=folder)"
job=${1:?$usage}
out=${2:?$usage}
arm_jobs=("$job" "${@:3}")
jobs=${JOBS:-results/ab_hindhip/jobs}
card() { head -n 1 "$1/gpu.txt" | cut -d, -f1; }  # the card a landed job trained on
for j in "${arm_jobs[@]}"; do
  [[ -d $j/eval && -f $j/gpu.txt ]] || { echo "$j: no eval/ or gpu.txt (a landed job?)" >&2; exit 2; }
  [[ $(card "$j") == $(card "$job") ]] || {
    echo "$j: trained on $(card "$j"), $job on $(card "$job"): one arm's root keys must share" \
      "a card" >&2
    exit 2
  }
done
base=${BASE:-}
if [[ -z $base ]]; then
  case $(card "$job") in
    *H100*) base=h100 ;;
    *H200*) base=h200 ;;
    *) echo "$job/gpu.txt: neither an H100 nor an H200; set BASE=h100 or h200" >&2; exit 2 ;;
  esac
fi
case $base in
  h100) recipe=(ref_metarl_abs05_h100 ref_metarl_abs05_h100_seed1 ref_metarl_abs05_h100_seed2) ;;
  h200) recipe=(ref_metarl_heading_abs05 ref_metarl_heading_abs05_seed1) ;;
  *) echo "BASE=$base: expected h100 or h200" >&2; exit 2 ;;
esac
arm=$(basename "$job")
arm=${arm#ref_metarl_}
(( ${#arm_jobs[@]} == 1 )) || arm=${arm%_[0-9]*}
evals=(); keys=(); curves=(); dirs=()
for k in "${!recipe[@]}"; do
  d=$jobs/${recipe[$k]}
  [[ -d $d/eval ]] || { echo "$d: the recipe's job is missing" >&2; exit 2; }
  evals+=("r$k=$d/eval"); keys+=("r$k"); dirs+=("$d")
  curves+=("recipe_k$k=$(ls -d "$d"/run_*)")
done
joined=$(IFS=,; echo "${keys[*]}")
# the arm: one job loaded under its name, or several joined under it (a0, a1, ...)
arm_evals=(); arm_keys=(); arm_join=(); arm_runs=()
for k in "${!arm_jobs[@]}"; do
  j=${arm_jobs[$k]}
  arm_runs+=("$(ls -d "$j"/run_*)"); curves+=("${arm}_k$k=${arm_runs[$k]}")
  if (( ${#arm_jobs[@]} == 1 )); then arm_evals=("$arm=$j/eval"); else
    arm_evals+=("a$k=$j/eval"); arm_keys+=("a$k")
  fi
done
if (( ${#arm_jobs[@]} > 1 )); then arm_join=(--join "$arm=$(IFS=,; echo "${arm_keys[*]}")"); fi
mkdir -p "$out"
python3 experiments/seed_table.py "${evals[@]}" "${arm_evals[@]}" --join "recipe=$joined" \
  "${arm_join[@]}" --versus "recipe,$arm" --out "$out/versus_recipe.md" > /dev/null
python3 experiments/ordering.py "${evals[@]}" "${arm_evals[@]}" --join "recipe=$joined" \
  "${arm_join[@]}" --out "$out/ordering.md" > /dev/null
python3 experiments/curve_ab.py "${curves[@]}" --at 120,180,240,300,330 --take-off 100 \
  --out "$out/curves" > /dev/null
python3 experiments/seed_training_vs_bar.py "${dirs[@]}" "${arm_jobs[@]}" \
  --out "$out/seeds_vs_training.md" > /dev/null
python3 experiments/seed_curves.py "${arm_runs[@]}" --out "$out/seed_curves" > /dev/null
for ck in "$job"/eval_it*; do  # checkpoints of the arm swept too (sweep_exports.py --step)
  [[ -d $ck ]] || continue
  it=${ck##*/eval_it}
  if (( ${#arm_jobs[@]} == 1 )); then
    pairs=("it$it=$ck" "$arm=$job/eval"); join_ck=()
  else  # each root key's checkpoint and newest (o<k>, n<k>), joined in key order
    pairs=(); new=(); old=()
    for k in "${!arm_jobs[@]}"; do
      j=${arm_jobs[$k]}
      [[ -d $j/eval_it$it ]] || { echo "$j: no eval_it$it; iteration $it not paired" >&2; continue 2; }
      pairs+=("o$k=$j/eval_it$it" "n$k=$j/eval"); old+=("o$k"); new+=("n$k")
    done
    join_ck=(--join "it$it=$(IFS=,; echo "${old[*]}")" --join "$arm=$(IFS=,; echo "${new[*]}")")
  fi
  python3 experiments/seed_table.py "${pairs[@]}" "${join_ck[@]}" --paired "it$it,$arm" \
    --out "$out/it${it}_versus_newest.md" > /dev/null
  echo "paired: the arm's seeds at iteration $it against their newest -> $out/it${it}_versus_newest.md"
done
echo "read $arm against the recipe's $base seeds -> $out"
sed -n '/^## Cells at the bar/,/^## Every seed/p' "$out/versus_recipe.md" | grep '^|'
