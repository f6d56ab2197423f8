#!/usr/bin/env bash
# The PPL probes of docs/PPL.md: changes and variants of PPL against today's, on two lifelong skills
# (grasp_banana, place_cube_on_plate: the two weakest of the default run, FWT 0.50 and 0.36), the
# default profile otherwise (2000 steps per skill as when the source ran, 2 FWT checkpoints, 50
# episodes), seed 0.
#
#   bash docs/ppl/run_probes.sh <source> [name ...]     (no name: all, in this order)
#   python docs/ppl/table.py runs/ppl12                  (the probe table)
#
# <source>: a finished default-profile PPL run (prompt.placement=pre_proj_raw) whose pre-training the
# lifelong probes copy (pretrain_from); its demos must be under runs/ppl12/demos/. The placement
# probes pre-train their own backbone (placement changes the architecture) for 2000 steps, all three
# placements alike, and learn one lifelong skill. Run one at a time on a quiet machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${PY:-.venv/bin/python}
source=$1; shift
# (and PPL without the weight deltas it now carries by default: ppl_rl.config.EARLIER_PPL; stages whose
# cosine decays to 0: ppl_rl.config.EARLIER_SCHEDULE)
two=("data.lifelong_skills=[grasp_banana,place_cube_on_plate]" "prompt.modes=[scoped]" train.lifelong_steps=2000
     train.lr_backbone=1e-3 train.lr_prompt=1e-3 prompt.delta_rank=0 train.lifelong_cosine_cycles=0.5)
# the source's pre-training settings (the default profile's when it ran)
copy="prompt.placement=pre_proj_raw train.pretrain_steps=10000 pretrain_from=$source"
# the placement probes: their own 2000-step pre-training, then grasp_banana only (the later override wins)
short="train.pretrain_steps=2000 data.lifelong_skills=[grasp_banana]"
declare -A probe=(
  # from the default run's pre-training (prompt.placement=pre_proj_raw)
  [base]="method=ppl prompt.new_init=random $copy"
  [query_init]="method=ppl prompt.new_init=query $copy"
  [alg1]="method=ppl_alg1 prompt.new_init=random $copy"
  [alg1_query_init]="method=ppl_alg1 prompt.new_init=query $copy"
  [query_init_lr1e-2]="method=ppl prompt.new_init=query train.lr_lifelong=1e-2 $copy"
  # placements, each with its own short pre-training (2000 steps) and one lifelong skill
  [place_pre_proj_raw]="method=ppl prompt.placement=pre_proj_raw prompt.new_init=random $short"
  [place_pre_proj]="method=ppl prompt.placement=pre_proj prompt.new_init=random $short"
  [place_post_proj]="method=ppl prompt.placement=post_proj prompt.new_init=random $short"
  [xattn]="method=ppl_xattn prompt.placement=pre_proj_raw prompt.new_init=random $short"
)
order=(base query_init alg1 alg1_query_init query_init_lr1e-2 place_pre_proj_raw place_pre_proj place_post_proj xattn)
names=("$@"); [ ${#names[@]} -eq 0 ] && names=("${order[@]}")
for name in "${names[@]}"; do
  [ -n "${probe[$name]:-}" ] || { echo "unknown probe $name; valid: ${order[*]}" >&2; exit 2; }
  # shellcheck disable=SC2086
  MUJOCO_GL=egl $py recipes/ppl_continual.py "${two[@]}" run_dir=runs/ppl12/$name ${probe[$name]}
done
