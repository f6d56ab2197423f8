"""Top-k mixture-of-experts feed-forward: routing, output and balance loss."""

from __future__ import annotations

import pytest
import torch

from ppl_rl.modules.moe import MoEFeedForward


def test_routing_shapes_and_weights():
    moe = MoEFeedForward(16, 32, n_experts=4, top_k=2)
    tokens = torch.randn(10, 16)
    idx, w, probs = moe.route(tokens)
    assert idx.shape == w.shape == (10, 2) and probs.shape == (10, 4)
    assert torch.allclose(w.sum(-1), torch.ones(10))
    assert (idx[:, 0] != idx[:, 1]).all()
    assert torch.equal(idx[:, 0], probs.argmax(-1))


def test_output_is_weighted_sum_of_top_k_experts():
    moe = MoEFeedForward(16, 32, n_experts=4, top_k=2).eval()
    x = torch.randn(2, 3, 16)
    out = moe(x)
    assert out.shape == x.shape
    flat = x.reshape(-1, 16)
    idx, w, _ = moe.route(flat)
    ref = torch.stack(
        [sum(w[n, j] * moe.experts[int(idx[n, j])](flat[n]) for j in range(2)) for n in range(flat.shape[0])]
    )
    assert torch.allclose(out.reshape(-1, 16), ref, atol=1e-5)


def test_balance_loss_uniform_and_collapsed():
    moe = MoEFeedForward(16, 32, n_experts=4, top_k=1)
    torch.nn.init.zeros_(moe.router.weight)  # uniform router probabilities
    moe(torch.randn(8, 16))
    assert torch.isclose(moe.aux_loss, torch.tensor(1.0))
    # A router that sends everything to expert 0 with high confidence is penalised.
    with torch.no_grad():
        moe.router.weight.zero_()
        moe.router.weight[0] = 10.0
    moe(torch.rand(8, 16) + 1.0)
    assert moe.aux_loss > 3.0
    assert torch.allclose(moe.expert_load, torch.tensor([1.0, 0, 0, 0]))
    moe.aux_loss.backward()
    assert moe.router.weight.grad is not None


def test_invalid_top_k():
    with pytest.raises(ValueError, match="top_k"):
        MoEFeedForward(16, 32, n_experts=2, top_k=3)
