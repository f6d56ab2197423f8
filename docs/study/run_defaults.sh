#!/usr/bin/env bash
# The tabletop study on today's defaults (5000 / 1000 steps, the backbone pre-trained at 3e-3 and
# PPL's prompts at 1e-3, PPL's weight deltas, each stage's cosine to half the peak): per seed,
# sequential fine-tuning (its multitask pre-training is the multitask row), ER and LoRA from that
# pre-training, and PPL (scoped and open evaluated in the same run). One run at a time, two
# threads each; a run that is killed resumes when the script is started again (finished runs are
# skipped).
#
#   bash docs/study/run_defaults.sh [seed ...]          (default: 0 1 2; OUT=runs/today)
#   python recipes/study_report.py out=<dir> runs/today/s*/{sequential,er,lora,ppl_defaults}
#
# OVERRIDES (space-separated) go to every run: docs/RESULTS.md's Part T was made before the stages'
# cosine stopped at half the peak, with OUT=runs/b5 OVERRIDES=train.lifelong_cosine_cycles=0.5.
#
# Seed S collects its demonstrations into $OUT/sS/demos with its first run (100 per pre-training
# skill, 50 per lifelong skill, data.seed=S).
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${PY:-.venv/bin/python}
out=${OUT:-runs/today}
read -r -a extra <<< "${OVERRIDES:-}"
export HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1} MUJOCO_GL=${MUJOCO_GL:-egl}
seeds=("$@"); [ ${#seeds[@]} -eq 0 ] && seeds=(0 1 2)
run() {  # run <seed> <name> <overrides...>
  local s=$1 name=$2; shift 2
  local r=$out/s$s
  [ -f "$r/$name/results.json" ] && return 0
  mkdir -p "$r"
  echo "$(date +%T) seed $s: $name"
  "$py" recipes/ppl_continual.py seed="$s" data.seed="$s" data.root="$r/demos" "$@" ${extra[@]+"${extra[@]}"} run_dir="$r/$name" \
      > "$r/$name.log" 2>&1
}
for s in "${seeds[@]}"; do
  run "$s" sequential method=sequential
  run "$s" er method=er pretrain_from="$out/s$s/sequential"
  run "$s" lora method=lora pretrain_from="$out/s$s/sequential"
  run "$s" ppl_defaults method=ppl
done
