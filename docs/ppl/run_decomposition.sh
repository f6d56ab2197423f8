#!/usr/bin/env bash
# The plasticity decomposition of docs/PPL.md, section 5: which frozen part of the backbone holds a
# new skill back. From one default PPL pre-training (seed 0), three weak lifelong skills, 50 episodes
# and 4 FWT checkpoints per stage (a curve per stage), scoped mode only. `base` is PPL as it is; every
# other probe copies its pre-training (pretrain_from) and changes one thing:
#   +<part>   PPL plus one backbone part trainable (prompt.unfreeze, a diagnostic: BWT is not 0)
#   the capacity and optimisation axes (components per skill, steps, learning rate);
#   the remedies (a new component's maps of the state or of the condition tokens).
#
# Two sets of rows:
#   flat       (the first table) the earlier backbone: flat state encoder, no state maps, on
#              grasp_banana, place_cube_on_plate, put_mug_in_drawer; out: runs/decomp. Its settings
#              are pinned here so that the rows reproduce under today's defaults.
#   defaults   (the second table) today's defaults (entity encoder, own state maps) on the three
#              skills still below sequential fine-tuning: place_cube_on_plate, close_drawer,
#              put_mug_in_drawer, 2 checkpoints per stage (the study's protocol); run folders
#              runs/s0/decomp_<probe>. PRETRAIN=<run> makes `base` copy the pre-training of a
#              default run beside them instead of pre-training itself.
#
#   bash docs/ppl/run_decomposition.sh [--set flat|defaults] [name ...]   (no name: all, in order)
#   python docs/ppl/decomposition.py runs/decomp | runs/s0 --set defaults   (the table and curves)
# Run one at a time on a quiet machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${PY:-.venv/bin/python}
set_name=flat
if [ "${1:-}" = "--set" ]; then set_name=$2; shift 2; fi
declare -A probe
# The training budget every row was made with (the default profile's before 5000 / 1000 steps at
# 3e-3; ppl_rl.config.EARLIER_BUDGET), and PPL as it was then: no weight deltas unless a row names
# them, mixed by the components' weights where it does (ppl_rl.config.EARLIER_PPL; the later
# override of a row wins); stages whose cosine decays to 0 (ppl_rl.config.EARLIER_SCHEDULE).
earlier=(train.pretrain_steps=10000 train.lifelong_steps=2000 train.lr_backbone=1e-3 train.lr_prompt=1e-3
         prompt.delta_rank=0 prompt.delta_mix=alpha train.lifelong_cosine_cycles=0.5)
case $set_name in
flat)
  out=${OUT:-runs/decomp}
  common=("data.lifelong_skills=[grasp_banana,place_cube_on_plate,put_mug_in_drawer]" "prompt.modes=[scoped]"
          eval.checkpoints_per_stage=4 method=ppl "${earlier[@]}")
  flat="policy.state_encoder=flat prompt.state_map=false"
  copy="pretrain_from=$out/base $flat"
  edemos="data.root=$out/demos/tabletop_img64_warm_pre100_life50_seed0_dis"
  probe=(
    [base]="$flat"
    [+state_encoder]="prompt.unfreeze=[state_encoder] $copy"
    [+cross_attn]="prompt.unfreeze=[cross_attn] $copy"
    [+text_proj]="prompt.unfreeze=[text_proj] $copy"
    [+cond_encoder]="prompt.unfreeze=[cond_encoder] $copy"
    [+self_attn]="prompt.unfreeze=[self_attn] $copy"
    [+ffn]="prompt.unfreeze=[ffn] $copy"
    [+final]="prompt.unfreeze=[final] $copy"
    [+backbone]="prompt.unfreeze=[backbone] $copy"
    [steps8000]="train.lifelong_steps=8000 $copy"
    [m_new20]="prompt.m_new=20 $copy"
    [lr1e-2]="train.lr_lifelong=1e-2 $copy"
    [lr1e-1]="train.lr_lifelong=1e-1 $copy"
    # the backbone change: the state read per entity (its own pre-training, on the same demos)
    [entity]="policy.state_encoder=entity prompt.state_map=false $edemos"
    # the remedy: each new component also carries a map of the normalised state (prompt.state_map),
    # mixed over every component in scope (the maps of the time: prompt.state_map_mix=pool)
    [state_map]="prompt.state_map=true prompt.state_map_mix=pool pretrain_from=$out/base policy.state_encoder=flat"
    [entity+state_map]="prompt.state_map=true prompt.state_map_mix=pool policy.state_encoder=entity
      pretrain_from=$out/entity $edemos"
  )
  order=(base +state_encoder +cross_attn +text_proj +cond_encoder +final +backbone +self_attn +ffn
         m_new20 steps8000 lr1e-2 lr1e-1 entity state_map entity+state_map)
  ;;
defaults)
  out=${OUT:-runs/s0}
  # The study's protocol (2 checkpoints per stage, demos in $out/demos), so that `base` can copy
  # the pre-training of a default run in $out (PRETRAIN=$out/<run>) and the rows compare with the
  # study's entries.
  common=("data.lifelong_skills=[place_cube_on_plate,close_drawer,put_mug_in_drawer]" "prompt.modes=[scoped]"
          method=ppl "${earlier[@]}")
  # PRETRAIN also stands in for `base`'s pre-training in the other probes, so that a probe can run
  # without `base` (its pre-training is then PRETRAIN's, and the rows compare by its digests).
  copy="pretrain_from=${PRETRAIN:-$out/decomp_base}"
  probe=(
    [base]="${PRETRAIN:+pretrain_from=$PRETRAIN}"
    [+state_encoder]="prompt.unfreeze=[state_encoder] $copy"
    [+cond_encoder]="prompt.unfreeze=[cond_encoder] $copy"
    [+cross_attn]="prompt.unfreeze=[cross_attn] $copy"
    [+self_attn]="prompt.unfreeze=[self_attn] $copy"
    [+ffn]="prompt.unfreeze=[ffn] $copy"
    [+final]="prompt.unfreeze=[final] $copy"
    [+backbone]="prompt.unfreeze=[backbone] $copy"
    [m_new20]="prompt.m_new=20 $copy"
    [lr1e-2]="train.lr_lifelong=1e-2 $copy"
    [lr1e-1]="train.lr_lifelong=1e-1 $copy"
    [lr3e-3]="train.lr_lifelong=3e-3 $copy"
    [token_map]="prompt.token_map=true $copy"
    [token_map_lr3e-3]="prompt.token_map=true prompt.token_map_lr=3e-3 $copy"
    [steps4000]="train.lifelong_steps=4000 $copy"
    # the remedy: new components that also carry rank-r changes of the self-attention's projections
    [delta_r2]="prompt.delta_rank=2 prompt.delta_lr=1e-2 $copy"
    [delta_r2_lr1e-3]="prompt.delta_rank=2 prompt.delta_lr=1e-3 $copy"
    [delta_r1]="prompt.delta_rank=1 prompt.delta_lr=1e-2 $copy"
    # the same, the new components initialised at weight 1 for the skill's mean query
    [delta_r2_query]="prompt.delta_rank=2 prompt.delta_lr=1e-2 prompt.new_init=query $copy"
  )
  order=(base +cross_attn +cond_encoder +ffn +self_attn +state_encoder +final +backbone m_new20 lr1e-2 lr1e-1
         lr3e-3 token_map token_map_lr3e-3 steps4000 delta_r2 delta_r2_lr1e-3 delta_r1 delta_r2_query)
  ;;
*) echo "unknown set $set_name; valid: flat defaults" >&2; exit 2 ;;
esac
names=("$@"); [ ${#names[@]} -eq 0 ] && names=("${order[@]}")
for name in "${names[@]}"; do
  [ -n "${probe[$name]+x}" ] || { echo "unknown probe $name in set $set_name; valid: ${order[*]}" >&2; exit 2; }
  # shellcheck disable=SC2086
  run_dir=$out/$name; [ $set_name = defaults ] && run_dir=$out/decomp_$name
  MUJOCO_GL=egl $py recipes/ppl_continual.py "${common[@]}" run_dir="$run_dir" ${probe[$name]}
done
