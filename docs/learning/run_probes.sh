#!/usr/bin/env bash
# Learning-curve probes behind docs/learning/curves.png: one skill learned from a near-blank
# backbone (200 pre-training steps on push_pot_handle), place_cube_on_plate with 50 demos, 4 FWT
# checkpoints of 50 episodes each. Run one at a time on a quiet machine:
#   bash docs/learning/run_probes.sh [name ...]      (no name: all of them, in this order)
#   python docs/learning/plot.py runs/learning
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${PY:-.venv/bin/python}
common=(method=sequential "data.pretrain_skills=[push_pot_handle]" "data.lifelong_skills=[place_cube_on_plate]"
        train.pretrain_steps=200 train.lr_backbone=1e-3 eval.episodes=50 eval.checkpoints_per_stage=4 "prompt.modes=[open]"
        train.lifelong_cosine_cycles=0.5)  # the stages' cosine to 0, as when the curves were made
declare -A probe=(
  # state normalised with the pre-training demos' range (policy.state_bounds=data, the earlier default)
  [sample_lr1e-3_b64]="policy.state_bounds=data policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000"
  [epsilon_lr1e-3_b64]="policy.state_bounds=data policy.prediction_type=epsilon train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000"
  # state normalised with the demos' range, the scene's where the demos' is constant (data_or_env)
  [de_sample_lr1e-3_b64]="policy.state_bounds=data_or_env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000"
  [de_sample_lr1e-3_b64_clean]="policy.state_bounds=data_or_env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000 data.action_label=clean data.root=runs/learning/demos_clean"
  [de_sample_lr1e-3_b64_exec4]="policy.state_bounds=data_or_env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000 policy.n_action_steps=4"
  [de_sample_lr3e-3_b64]="policy.state_bounds=data_or_env policy.prediction_type=sample train.lr_lifelong=3e-3 train.batch_size=64 train.lifelong_steps=4000"
  [de_sample_lr3e-4_b64]="policy.state_bounds=data_or_env policy.prediction_type=sample train.lr_lifelong=3e-4 train.batch_size=64 train.lifelong_steps=4000"
  [de_sample_lr1e-3_b128]="policy.state_bounds=data_or_env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=128 train.lifelong_steps=2000"
  [de_sample_lr1e-3_b32]="policy.state_bounds=data_or_env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=32 train.lifelong_steps=8000"
  [de_epsilon_lr1e-3_b64]="policy.state_bounds=data_or_env policy.prediction_type=epsilon train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000"
  # state normalised with the scene's bounds (policy.state_bounds=env)
  [env_sample_lr1e-3_b64]="policy.state_bounds=env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000"
  [env_epsilon_lr1e-3_b64]="policy.state_bounds=env policy.prediction_type=epsilon train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000"
  [env_sample_lr1e-3_b64_clean]="policy.state_bounds=env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000 data.action_label=clean data.root=runs/learning/demos_clean"
  [env_sample_lr3e-3_b64]="policy.state_bounds=env policy.prediction_type=sample train.lr_lifelong=3e-3 train.batch_size=64 train.lifelong_steps=4000"
  [env_sample_lr3e-4_b64]="policy.state_bounds=env policy.prediction_type=sample train.lr_lifelong=3e-4 train.batch_size=64 train.lifelong_steps=4000"
  [env_sample_lr1e-3_b64_exec4]="policy.state_bounds=env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000 policy.n_action_steps=4"
  [env_sample_lr1e-3_b128]="policy.state_bounds=env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=128 train.lifelong_steps=2000"
  [env_sample_lr1e-3_b32]="policy.state_bounds=env policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=32 train.lifelong_steps=8000"
)
order=(sample_lr1e-3_b64 epsilon_lr1e-3_b64 de_sample_lr1e-3_b64 de_sample_lr1e-3_b64_clean
       de_sample_lr1e-3_b64_exec4 de_sample_lr3e-3_b64 de_sample_lr3e-4_b64 de_sample_lr1e-3_b128
       de_sample_lr1e-3_b32 de_epsilon_lr1e-3_b64 env_sample_lr1e-3_b64 env_sample_lr1e-3_b64_clean env_sample_lr3e-3_b64
       env_sample_lr1e-3_b128 env_sample_lr1e-3_b64_exec4 env_epsilon_lr1e-3_b64 env_sample_lr3e-4_b64 env_sample_lr1e-3_b32)
names=("$@"); [ ${#names[@]} -eq 0 ] && names=("${order[@]}")
for name in "${names[@]}"; do
  [ -n "${probe[$name]:-}" ] || { echo "unknown probe $name; valid: ${order[*]}" >&2; exit 2; }
  # shellcheck disable=SC2086
  MUJOCO_GL=egl $py recipes/ppl_continual.py "${common[@]}" run_dir=runs/learning/$name ${probe[$name]}
done
