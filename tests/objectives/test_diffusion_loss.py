"""DiffusionLoss: keys, finite scalars, gradient routing, prompt module, learning on a tiny batch."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from ppl_rl.keys import ACTION, PROMPT, PROMPT_QUERY, STATE, STATE_HISTORY, TEXT_EMBEDDING
from ppl_rl.modules.actor import DiffusionPolicy
from ppl_rl.objectives import DiffusionLoss

S, A, DT, D, L, LP = 6, 4, 16, 32, 2, 8
STATS = {
    STATE: {"min": -3 * torch.ones(S), "max": 3 * torch.ones(S)},
    ACTION: {"min": -torch.ones(A), "max": torch.ones(A)},
}


def _policy(**kw) -> DiffusionPolicy:
    policy = DiffusionPolicy(state_dim=S, action_dim=A, text_dim=DT, d_model=D, n_layers=L, **kw)
    policy.set_normalization_stats(STATS)
    return policy


def _batch(b: int = 8) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            STATE_HISTORY: torch.randn(b, 2, S, generator=g),
            TEXT_EMBEDDING: torch.randn(b, DT, generator=g),
            ACTION: torch.rand(b, 16, A, generator=g) * 2 - 1,
            PROMPT_QUERY: torch.randn(b, 8, generator=g),
        },
        [b],
    )


class _FakePool(torch.nn.Module):
    """Pool-like stand-in: prompt = sum_m alpha_m P_m with alpha from the query."""

    def __init__(self, m: int = 5):
        super().__init__()
        self.components = torch.nn.Parameter(torch.randn(m, L, LP, D) * 0.1)
        self.keys = torch.nn.Parameter(torch.randn(m, 8))

    def forward(self, query):
        alpha = torch.nn.functional.cosine_similarity(query[:, None], self.keys[None], dim=-1)
        return torch.einsum("bm,mlpd->blpd", alpha, self.components)


def _prompt_module(m: int = 5) -> TensorDictModule:
    return TensorDictModule(_FakePool(m), in_keys=[PROMPT_QUERY], out_keys=[PROMPT])


def test_keys_and_finite_scalars():
    loss = DiffusionLoss(_policy())
    out = loss(_batch())
    assert set(out.keys()) == set(loss.out_keys)
    assert [k for k in out.keys() if k.startswith("loss")] == ["loss_diffusion"]  # noqa: SIM118
    assert out.batch_size == torch.Size([]) and out["loss_diffusion"].shape == ()
    assert torch.isfinite(out["loss_diffusion"])
    buckets = [out[k] for k in out.keys() if k.startswith("mse_t")]  # noqa: SIM118
    assert len(buckets) == 4 and any(torch.isfinite(b) for b in buckets)
    assert not any(b.requires_grad for b in buckets)


def test_set_keys_remaps_inputs():
    loss = DiffusionLoss(_policy())
    loss.set_keys(action="expert_action", state_history=("obs", "hist"))
    td = _batch()
    td.rename_key_(ACTION, "expert_action")
    td.rename_key_(STATE_HISTORY, ("obs", "hist"))
    assert "expert_action" in loss.in_keys
    assert torch.isfinite(loss(td)["loss_diffusion"])
    with pytest.raises(ValueError, match="accepted"):
        loss.set_keys(reward="r")


def test_only_prompts_get_gradients_when_everything_else_is_frozen():
    policy, prompts = _policy(), _prompt_module()
    loss = DiffusionLoss(policy, prompt_module=prompts)
    policy.requires_grad_(False)
    prompts.module.keys.requires_grad_(False)
    loss(_batch())["loss_diffusion"].backward()
    assert prompts.module.components.grad is not None and prompts.module.components.grad.abs().sum() > 0
    assert prompts.module.keys.grad is None
    assert all(p.grad is None for p in policy.parameters())


def test_gradients_reach_every_policy_parameter_in_pretraining():
    policy, prompts = _policy(), _prompt_module()
    loss = DiffusionLoss(policy, prompt_module=prompts)
    loss(_batch())["loss_diffusion"].backward()
    missing = [n for n, p in loss.named_parameters() if p.grad is None]
    assert missing == []


def test_prompt_read_from_batch_without_module():
    policy = _policy()
    loss = DiffusionLoss(policy)
    td = _batch()
    torch.manual_seed(0)
    plain = loss(td)["loss_diffusion"]
    td[PROMPT] = torch.randn(8, L, LP, D)
    torch.manual_seed(0)
    assert not torch.isclose(loss(td)["loss_diffusion"], plain)


def test_moe_balance_term():
    loss = DiffusionLoss(_policy(ffn="moe", n_experts=4), moe_balance_coef=0.1)
    out = loss(_batch())
    assert {"loss_diffusion", "loss_moe_balance", "moe_balance"} <= set(out.keys())
    assert torch.isclose(out["loss_moe_balance"], 0.1 * out["moe_balance"])
    assert out["loss_moe_balance"].requires_grad and not out["moe_balance"].requires_grad


def test_loss_decreases_on_a_tiny_batch():
    policy = _policy(dropout=0.0)
    loss = DiffusionLoss(policy, prompt_module=_prompt_module())
    opt = torch.optim.AdamW(loss.parameters(), lr=3e-3)
    td = _batch(16)

    def evaluate() -> float:
        torch.manual_seed(123)  # same noise and timesteps for the before/after comparison
        with torch.no_grad():
            return loss(td)["loss_diffusion"].item()

    before = evaluate()
    for _ in range(50):
        opt.zero_grad()
        loss(td)["loss_diffusion"].backward()
        opt.step()
    after = evaluate()
    assert math.isfinite(after) and after < 0.7 * before, (before, after)
