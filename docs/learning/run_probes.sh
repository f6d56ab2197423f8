#!/usr/bin/env bash
# Learning-curve probes behind docs/learning/curves.png (one skill learned from a near-blank backbone:
# 200 pre-training steps on push_pot_handle, then place_cube_on_plate with 50 demos, 4 FWT
# checkpoints of 50 episodes each). Run one at a time on a quiet machine; then
#   python docs/learning/plot.py runs/learning
set -euo pipefail
cd "$(dirname "$0")/../.."
py=${PY:-.venv/bin/python}
common=(method=sequential "data.pretrain_skills=[push_pot_handle]" "data.lifelong_skills=[place_cube_on_plate]"
        train.pretrain_steps=200 eval.episodes=50 eval.checkpoints_per_stage=4 "prompt.modes=[open]")
run() { name=$1; shift; MUJOCO_GL=egl $py recipes/ppl_continual.py "${common[@]}" run_dir=runs/learning/$name "$@"; }
only=${1:-all}
[[ $only == all || $only == sample ]]    && run sample_lr1e-3_b64 policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000
[[ $only == all || $only == epsilon ]]   && run epsilon_lr1e-3_b64 policy.prediction_type=epsilon train.lr_lifelong=1e-3 train.batch_size=64 train.lifelong_steps=4000
[[ $only == all || $only == lr ]]        && run sample_lr3e-4_b64 policy.prediction_type=sample train.lr_lifelong=3e-4 train.batch_size=64 train.lifelong_steps=4000
[[ $only == all || $only == b32 ]]       && run sample_lr1e-3_b32 policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=32 train.lifelong_steps=8000
[[ $only == all || $only == b128 ]]      && run sample_lr1e-3_b128 policy.prediction_type=sample train.lr_lifelong=1e-3 train.batch_size=128 train.lifelong_steps=2000
exit 0
