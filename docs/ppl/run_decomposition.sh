#!/usr/bin/env bash
# The plasticity decomposition of docs/PPL.md, section 5: which frozen part of the backbone holds a
# new skill back. From one default PPL pre-training (seed 0), the three weakest lifelong skills
# (grasp_banana, place_cube_on_plate, put_mug_in_drawer), 50 episodes and 4 FWT checkpoints per stage
# (a curve per stage), scoped mode only. `base` is PPL as it is and pre-trains (default profile); every
# other probe copies its pre-training (pretrain_from) and changes one thing:
#   +<part>   PPL plus one backbone part trainable (prompt.unfreeze, a diagnostic: BWT is not 0)
#   the capacity and optimisation axes (components per skill, steps, learning rate);
#   `entity` pre-trains its own backbone whose state encoder reads each entity as a token;
#   `state_map` and `entity+state_map` add the remedy (prompt.state_map) to PPL on either backbone.
#
#   bash docs/ppl/run_decomposition.sh [name ...]     (no name: all, in this order)
#   python docs/ppl/decomposition.py runs/decomp      (the table and the curves figure)
# Run one at a time on a quiet machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${PY:-.venv/bin/python}
out=${OUT:-runs/decomp}
common=("data.lifelong_skills=[grasp_banana,place_cube_on_plate,put_mug_in_drawer]" "prompt.modes=[scoped]"
        eval.checkpoints_per_stage=4 method=ppl)
copy="pretrain_from=$out/base"
declare -A probe=(
  [base]=""
  [+state_encoder]="prompt.unfreeze=[state_encoder] $copy"
  [+cross_attn]="prompt.unfreeze=[cross_attn] $copy"
  [+text_proj]="prompt.unfreeze=[text_proj] $copy"
  [+cond_encoder]="prompt.unfreeze=[cond_encoder] $copy"
  [+self_attn]="prompt.unfreeze=[self_attn] $copy"
  [+ffn]="prompt.unfreeze=[ffn] $copy"
  [+final]="prompt.unfreeze=[final] $copy"
  [+backbone]="prompt.unfreeze=[backbone] $copy"
  [steps8000]="train.lifelong_steps=8000 eval.checkpoints_per_stage=4 $copy"
  [m_new20]="prompt.m_new=20 $copy"
  [lr1e-2]="train.lr_lifelong=1e-2 $copy"
  [lr1e-1]="train.lr_lifelong=1e-1 $copy"
  # the backbone change: the state read per entity (its own pre-training, on the same demos)
  [entity]="policy.state_encoder=entity data.root=$out/demos/tabletop_img64_warm_pre100_life50_seed0_dis"
  # the remedy: each new component also carries a map of the normalised state (prompt.state_map)
  [state_map]="prompt.state_map=true $copy"
  [entity+state_map]="prompt.state_map=true policy.state_encoder=entity pretrain_from=$out/entity
    data.root=$out/demos/tabletop_img64_warm_pre100_life50_seed0_dis"
)
order=(base +state_encoder +cross_attn +text_proj +cond_encoder +final +backbone +self_attn +ffn
       m_new20 steps8000 lr1e-2 lr1e-1 entity state_map entity+state_map)
names=("$@"); [ ${#names[@]} -eq 0 ] && names=("${order[@]}")
for name in "${names[@]}"; do
  [ -n "${probe[$name]+x}" ] || { echo "unknown probe $name; valid: ${order[*]}" >&2; exit 2; }
  # shellcheck disable=SC2086
  MUJOCO_GL=egl $py recipes/ppl_continual.py "${common[@]}" run_dir="$out/$name" ${probe[$name]}
done
