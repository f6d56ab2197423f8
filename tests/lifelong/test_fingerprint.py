"""``Strategy.fingerprint`` sees every tensor a skill's policy computes with, and nothing else.

Equal fingerprints make the stage loop reuse an earlier evaluation, so a tensor the policy reads
but the fingerprint misses would reuse a stale result; a tensor the fingerprint hashes but the
policy does not read only costs a needless evaluation. Each test flips one bit of one tensor of
``strategy.modules.state_dict()`` at a time (the lowest bit of its first byte: one ulp of a
float32 on a little-endian machine) and checks which fingerprints move.

What a skill's policy does *not* read is taken from the modules, not from the fingerprint code:
the parameters of the other skills' LoRA adapters (``TaskLoRA.adapter_parameters``) and, in the
``scoped`` mode of PPL, the prompt-pool chunks added after the skill was learned. For those the
policy's action chunk itself is checked to stay bit-identical under a large perturbation.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ppl_rl import keys
from ppl_rl.config import load_config
from ppl_rl.envs import get_suite
from ppl_rl.lifelong.strategies import make_strategy, unit_stats

S_DIM, A_DIM, TEXT_DIM = 31, 4, 32
#: Skills in the order they are learned: one pre-training skill, then two lifelong stages.
SKILLS = ("grasp_cube", "grasp_banana", "press_button")
IDS = {s: get_suite("tabletop").skill(s).index for s in SKILLS}


def _stats() -> dict:
    return unit_stats(S_DIM, A_DIM)


def _strategy(method: str):
    s = make_strategy(load_config(["profile=smoke", f"method={method}"]), S_DIM, A_DIM, TEXT_DIM, _stats())
    s.setup_pretrain()
    s.register_skill(SKILLS[0], IDS[SKILLS[0]])
    s.modules.eval()
    return s


def _add_stage(s, stage: int) -> None:
    skill = SKILLS[stage]
    s.setup_stage(stage, skill, IDS[skill])
    s.register_skill(skill, IDS[skill])
    s.modules.eval()


def _modes(s) -> tuple[str, ...]:
    return ("open", "scoped") if s.uses_prompts else ("open",)


def _flip(t: torch.Tensor) -> None:
    assert t.is_contiguous() and t.numel() > 0
    t.view(-1)[:1].view(torch.uint8)[0] ^= 1  # xor: flipping again restores the tensor exactly


def _tensors(s) -> dict[str, torch.Tensor]:
    # state_dict() entries share storage with the parameters and buffers: flipping one changes the model.
    return {k: v for k, v in s.modules.state_dict().items() if isinstance(v, torch.Tensor)}


def _not_read(s, skill: str, mode: str) -> set[int]:
    """data_ptr of every tensor the policy of ``skill`` (learned at its stage) does not compute with."""
    learned = SKILLS.index(skill)
    out = set()
    if hasattr(s, "lora"):
        for other in s.lora.adapters:
            if other != skill:
                out |= {p.data_ptr() for p in s.lora.adapter_parameters(other).values()}
    if s.uses_prompts and mode == "scoped":
        # Chunk 0 is pre-training's, chunk i the i-th lifelong stage's.
        for plist in s.pool.chunk_lists:  # P, K, A and the state maps O
            out |= {p.data_ptr() for i, p in enumerate(plist) if i > learned}
        for factors in (s.pool.DA, s.pool.DB):  # the weight deltas, keyed by their chunk
            out |= {p.data_ptr() for c, p in factors.items() if int(c) > learned}
    return out


def _actions(s, skill: str, mode: str) -> torch.Tensor:
    """The action chunk of the skill's evaluation actor on a fixed batch (sampling seeded)."""
    g = torch.Generator().manual_seed(0)
    td = TensorDict({
        keys.STATE_HISTORY: torch.rand(3, 2, S_DIM, generator=g) * 2 - 1,
        keys.TEXT_EMBEDDING: torch.randn(3, TEXT_DIM, generator=g),
        keys.FLOW: torch.randn(3, 2, 32, 32, generator=g),
        keys.SKILL_ID: torch.full((3, 1), IDS[skill]),
    }, batch_size=[3])
    actor = s.eval_policy(torch.nn.Identity(), skill, IDS[skill], mode=mode, seed=0).module[-1]
    with torch.no_grad():
        return actor(td)[keys.ACTION_CHUNK].clone()


def _check_every_tensor(s, learned: list[str]) -> int:
    """Flips each tensor once; returns how many (skill, mode, tensor) cases were checked."""
    cases = [(skill, mode) for skill in learned for mode in _modes(s)]
    base = {c: s.fingerprint(c[0], IDS[c[0]], c[1]) for c in cases}
    skip = {c: _not_read(s, *c) for c in cases}
    tensors = _tensors(s)
    n = 0
    for name, t in tensors.items():
        _flip(t)
        try:
            for c in cases:
                moved = s.fingerprint(c[0], IDS[c[0]], c[1]) != base[c]
                if t.data_ptr() in skip[c]:
                    assert not moved, f"{s.name} {c}: {name} is not read by the policy, yet moves it"
                else:
                    assert moved, f"{s.name} {c}: a bit flip in {name} leaves the fingerprint unchanged"
                n += 1
        finally:
            _flip(t)
    assert {c: s.fingerprint(c[0], IDS[c[0]], c[1]) for c in cases} == base  # restored exactly
    return n


@pytest.mark.parametrize("method", ["multitask", "lora", "ppl"])
def test_every_tensor_read_moves_the_fingerprint_after_pretraining(method):
    s = _strategy(method)
    n = _check_every_tensor(s, [SKILLS[0]])
    assert n == len(_tensors(s)) * len(_modes(s))


@pytest.mark.parametrize("method", ["lora", "ppl"])
def test_fingerprints_through_two_lifelong_stages(method):
    s = _strategy(method)
    before = {m: s.fingerprint(SKILLS[0], IDS[SKILLS[0]], m) for m in _modes(s)}
    acts = {m: _actions(s, SKILLS[0], m) for m in _modes(s)}
    _add_stage(s, 1)
    _check_every_tensor(s, list(SKILLS[:2]))
    _add_stage(s, 2)
    _check_every_tensor(s, list(SKILLS))
    # The old skill's own policy is untouched by the stages: same fingerprint where it reads
    # nothing new (LoRA, scoped PPL), and then the very same actions, which is what reuse assumes.
    for m in _modes(s):
        same = s.fingerprint(SKILLS[0], IDS[SKILLS[0]], m) == before[m]
        assert same == (method == "lora" or m == "scoped"), m
        assert torch.equal(_actions(s, SKILLS[0], m), acts[m]) == same, m


@pytest.mark.parametrize("method", ["lora", "ppl"])
def test_tensors_an_old_skill_does_not_read_leave_its_actions_unchanged(method):
    # The other side of the fingerprint's exclusions: perturbing the new adapters / new prompt
    # components a lot changes nothing an old skill's policy (scoped, for PPL) computes.
    s = _strategy(method)
    _add_stage(s, 1)
    _add_stage(s, 2)
    mode = "scoped" if s.uses_prompts else "open"
    checked = 0
    for skill in SKILLS[:2]:
        skip = _not_read(s, skill, mode)
        assert skip, f"{skill}: nothing excluded, the check would be empty"
        ref, fp = _actions(s, skill, mode), s.fingerprint(skill, IDS[skill], mode)
        for name, t in _tensors(s).items():
            if t.data_ptr() not in skip:
                continue
            saved = t.clone()
            with torch.no_grad():
                t.add_(0.5)
            try:
                assert torch.equal(_actions(s, skill, mode), ref), f"{skill}: {name} changed its actions"
                assert s.fingerprint(skill, IDS[skill], mode) == fp
            finally:
                with torch.no_grad():
                    t.copy_(saved)
            checked += 1
    assert checked > 0
