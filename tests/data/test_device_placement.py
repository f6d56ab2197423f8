"""``device=`` reaches every tensor a run trains or samples with (checked on the ``meta`` device).

No GPU is needed to see what would silently stay on the CPU: a module attribute holding a plain
tensor or generator (not a parameter or buffer: ``.to(device)`` does not move it), a component
added to a module after it was moved (a stage's LoRA adapters, a pool chunk), or a sampled batch
left on the CPU. ``meta`` tensors carry a device but no data, so every placement shows, and
nothing is computed.
"""

from __future__ import annotations

import pytest
import torch
from demo_synth import write_skill

from ppl_rl.config import load_config
from ppl_rl.data.dataset import DemoDataset, MultiSkillDataset, make_replay_subset
from ppl_rl.envs.sim import STATE_DIM
from ppl_rl.lifelong.strategies import STRATEGIES, make_strategy, unit_stats

S, A, T = STATE_DIM, 7, 32  # the tabletop's state: the default entity encoder reads its layout
STATS = unit_stats(S, A)
#: PPL expands its pool orthogonally to the components it has (it reads their values), which a
#: tensor without data cannot give: its stages are placed on the CPU-only path of the
#: pool's own test (``tests/modules/test_prompt_pool.py``), its pre-training structure here.
READS_VALUES_AT_EXPANSION = {m for m, cls in STRATEGIES.items() if cls.uses_prompts and m != "ppl_no_pretrain_prompts"}


def _strategy(method: str):
    return make_strategy(load_config(["profile=smoke", f"method={method}", "text_encoder=tiny-clip"]), S, A, T, STATS)


@pytest.mark.parametrize("method", sorted(STRATEGIES))
def test_no_module_keeps_a_tensor_that_to_device_would_not_move(method):
    s = _strategy(method)
    loose = []
    for name, module in s.modules.named_modules():
        for attr, value in vars(module).items():
            if attr in ("_parameters", "_buffers", "_modules"):
                continue
            values = value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) else [value]
            loose += [f"{name}.{attr}" for v in values if isinstance(v, (torch.Tensor, torch.Generator))]
    assert not loose, f"plain tensor attributes (not parameters or buffers): {loose}"


@pytest.mark.parametrize("method", sorted(STRATEGIES))
def test_what_a_stage_adds_is_placed_on_the_modules_device(method):
    s = _strategy(method)
    s.modules.to("meta")
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    if s.lifelong and method not in READS_VALUES_AT_EXPANSION:
        s.setup_stage(1, "grasp_banana", 4, data=None)
        s.register_skill("grasp_banana", 4)
    off = [n for n, t in [*s.modules.named_parameters(), *s.modules.named_buffers()] if t.device.type != "meta"]
    assert not off, f"left on another device: {off}"


def test_sampled_batches_are_on_the_datasets_device(tmp_path):
    write_skill(tmp_path, "grasp_cube", [7, 3, 12], skill_id=0)
    write_skill(tmp_path, "open_drawer", [5, 9], skill_id=2, offset=0.5)
    kw = dict(suite="tabletop", n_obs_steps=2, horizon=4, with_flow=True, with_image=True, device="meta")
    a, b = DemoDataset(tmp_path, "grasp_cube", seed=0, **kw), DemoDataset(tmp_path, "open_drawer", seed=1, **kw)
    for sampler in (a, MultiSkillDataset.from_datasets([a, b], seed=0), make_replay_subset(b, 1, seed=0)):
        batch = sampler.sample(6)
        off = [k for k, v in batch.items(True, True) if v.device.type != "meta"]
        assert not off, f"{type(sampler).__name__}: {off} not on the dataset's device"
