"""Tests for ppl_rl.modules.query."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from ppl_rl.keys import FLOW, PROMPT, PROMPT_QUERY, TEXT_EMBEDDING
from ppl_rl.modules.prompt_pool import PrimitivePromptPool
from ppl_rl.modules.query import FlowEncoder, MotionAwareQuery

DT, DQ, HW = 12, 8, 16


def make_td(*batch):
    return TensorDict(
        {TEXT_EMBEDDING: torch.randn(*batch, DT), FLOW: torch.randn(*batch, 2, HW, HW)},
        batch_size=list(batch),
    )


def test_shapes_tensordict_and_tensors():
    qnet = MotionAwareQuery(DT, DQ, hidden_dim=32, flow_feature_dim=16)
    assert qnet.in_keys == [TEXT_EMBEDDING, FLOW] and qnet.out_keys == [PROMPT_QUERY]
    td = make_td(3, 4)
    q = qnet(td.clone())[PROMPT_QUERY]
    assert q.shape == (3, 4, DQ)
    assert torch.allclose(q, qnet(td[TEXT_EMBEDDING], td[FLOW]))
    # No batch dims (env step) works too and agrees with the batched result.
    assert torch.allclose(qnet(td[0, 0][TEXT_EMBEDDING], td[0, 0][FLOW]), q[0, 0], atol=1e-6)


def test_flow_changes_query_and_gradients_reach_phi():
    qnet = MotionAwareQuery(DT, DQ, hidden_dim=32, flow_feature_dim=16)
    text = torch.randn(2, DT)
    still = qnet(text, torch.zeros(2, 2, HW, HW))
    moving = torch.zeros(2, 2, HW, HW)
    moving[:, 0, 4:12, 4:12] = 3.0
    q = qnet(text, moving)
    assert not torch.allclose(still, q)
    q.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in qnet.phi.parameters() if p.ndim > 1)


def test_text_only_has_no_flow_branch():
    qnet = MotionAwareQuery(DT, DQ, query="text", hidden_dim=32)
    assert qnet.phi is None and qnet.in_keys == [TEXT_EMBEDDING]
    assert not any(n.startswith("phi") for n, _ in qnet.named_parameters())
    full = MotionAwareQuery(DT, DQ, hidden_dim=32)
    assert sum(p.numel() for p in qnet.parameters()) < sum(p.numel() for p in full.parameters())
    td = TensorDict({TEXT_EMBEDDING: torch.randn(5, DT)}, batch_size=[5])  # no flow needed
    assert qnet(td)[PROMPT_QUERY].shape == (5, DQ)


def test_bad_inputs_name_key_and_shape():
    qnet = MotionAwareQuery(DT, DQ, hidden_dim=32)
    with pytest.raises(ValueError, match=rf"text_embedding.*\[\.\.\., {DT}\]"):
        qnet(torch.randn(2, DT + 1), torch.randn(2, 2, HW, HW))
    with pytest.raises(ValueError, match=r"flow.*\[2, 2, H, W\]"):
        qnet(torch.randn(2, DT), torch.randn(2, 3, HW, HW))
    with pytest.raises(ValueError, match="flow"):
        qnet(torch.randn(2, DT), torch.randn(3, 2, HW, HW))
    with pytest.raises(KeyError, match="flow"):
        qnet(TensorDict({TEXT_EMBEDDING: torch.randn(2, DT)}, batch_size=[2]))
    with pytest.raises(ValueError, match="unknown query 'image'.*text_flow"):
        MotionAwareQuery(DT, DQ, query="image")
    with pytest.raises(ValueError, match="flow_scale"):
        FlowEncoder(flow_scale=0.0)


def test_query_feeds_the_pool_in_a_sequential():
    qnet = MotionAwareQuery(DT, DQ, hidden_dim=32, flow_feature_dim=16)
    pool = PrimitivePromptPool(4, n_layers=2, prompt_length=4, embed_dim=8, query_dim=DQ)
    policy_head = TensorDictSequential(qnet, pool)
    out = policy_head(make_td(3))
    assert out[PROMPT].shape == (3, 2, 4, 8)
    out[PROMPT].sum().backward()
    assert qnet.f_prompt[0].weight.grad is not None and pool.P[0].grad is not None
