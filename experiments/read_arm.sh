#!/usr/bin/env bash
# Read one landed A/B arm of the recipe (reproduce.sh ab NAME) against the recipe's seeds on the
# same card model, on any CPU in well under a minute (the slow per-seed probes are separate):
#
#   bash experiments/read_arm.sh results/ab_hindhip/jobs/ref_metarl_initstd15_abs05_0 \
#     results/ab_hindhip/initstd15
#
# BASE (default: from the job's gpu.txt) picks the recipe's seeds on that card:
#   h100  abs05_h100, abs05_h100_seed1, abs05_h100_seed2 (15 seeds, root keys 0, 1, 2)
#   h200  heading_abs05, heading_abs05_seed1 (10 seeds, root keys 0, 1)
# JOBS (default results/ab_hindhip/jobs) is the folder holding them. Writes into OUT_DIR:
#   versus_recipe.md       seed_table.py: every seed's cells, the arm minus the recipe per lock
#   ordering.md            ordering.py: lock groups, at_bar, the config settings that differ
#   curves.md / curves_*.png   curve_ab.py: training return at equal wall-clock, take-off
#   seeds_vs_training.md   seed_training_vs_bar.py: each seed's misses beside its curve
#   itN_versus_newest.md   for each JOB_DIR/eval_itN (sweep_exports.py --step N): seed_table.py
#                          --paired, the same seeds at iteration N against their newest
set -euo pipefail
cd "$(dirname "$0")/.."
job=${1:?usage: read_arm.sh JOB_DIR OUT_DIR (BASE=h100|h200 JOBS=folder)}
out=${2:?usage: read_arm.sh JOB_DIR OUT_DIR (BASE=h100|h200 JOBS=folder)}
jobs=${JOBS:-results/ab_hindhip/jobs}
[[ -d $job/eval && -f $job/gpu.txt ]] || { echo "$job: no eval/ or gpu.txt (a landed job?)" >&2; exit 2; }
base=${BASE:-}
if [[ -z $base ]]; then
  case $(head -n 1 "$job/gpu.txt") in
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
evals=(); keys=(); curves=(); dirs=()
for k in "${!recipe[@]}"; do
  d=$jobs/${recipe[$k]}
  [[ -d $d/eval ]] || { echo "$d: the recipe's job is missing" >&2; exit 2; }
  evals+=("r$k=$d/eval"); keys+=("r$k"); dirs+=("$d")
  curves+=("recipe_k$k=$(ls -d "$d"/run_*)")
done
joined=$(IFS=,; echo "${keys[*]}")
mkdir -p "$out"
python3 experiments/seed_table.py "${evals[@]}" "$arm=$job/eval" --join "recipe=$joined" \
  --versus "recipe,$arm" --out "$out/versus_recipe.md" > /dev/null
python3 experiments/ordering.py "${evals[@]}" "$arm=$job/eval" --join "recipe=$joined" \
  --out "$out/ordering.md" > /dev/null
python3 experiments/curve_ab.py "${curves[@]}" "${arm}_k0=$(ls -d "$job"/run_*)" \
  --at 120,180,240,300,330 --take-off 100 --out "$out/curves" > /dev/null
python3 experiments/seed_training_vs_bar.py "${dirs[@]}" "$job" --out "$out/seeds_vs_training.md" \
  > /dev/null
for ck in "$job"/eval_it*; do  # checkpoints of the arm swept too (sweep_exports.py --step)
  [[ -d $ck ]] || continue
  it=${ck##*/eval_it}
  python3 experiments/seed_table.py "it$it=$ck" "$arm=$job/eval" --paired "it$it,$arm" \
    --out "$out/it${it}_versus_newest.md" > /dev/null
  echo "paired: the arm's seeds at iteration $it against their newest -> $out/it${it}_versus_newest.md"
done
echo "read $arm against the recipe's $base seeds -> $out"
sed -n '/^## Cells at the bar/,/^## Every seed/p' "$out/versus_recipe.md" | grep '^|'
