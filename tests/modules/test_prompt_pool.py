"""Tests for ppl_rl.modules.prompt_pool."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from ppl_rl.keys import (
    PROMPT,
    PROMPT_DELTA_DOWN,
    PROMPT_DELTA_UP,
    PROMPT_QUERY,
    PROMPT_STATE_MAP,
    PROMPT_TOKEN_MAP,
    PROMPT_WEIGHTS,
    SKILL_ID,
)
from ppl_rl.modules.prompt_pool import PrimitivePromptPool, orthogonal_rows, split_prompt

L, LP, D, DQ = 2, 4, 8, 12


def make_pool(m: int = 3, **kw) -> PrimitivePromptPool:
    return PrimitivePromptPool(m, n_layers=L, prompt_length=LP, embed_dim=D, query_dim=DQ, **kw)


def flat(plist) -> torch.Tensor:
    return torch.cat([p.detach().reshape(p.shape[0], -1) for p in plist])


def test_alpha_and_prompt_by_hand():
    pool = PrimitivePromptPool(2, n_layers=1, prompt_length=2, embed_dim=1, query_dim=2)
    with torch.no_grad():
        pool.K[0].copy_(torch.tensor([[1.0, 0.0], [1.0, 1.0]]))
        pool.A[0].copy_(torch.tensor([[2.0, 1.0], [1.0, -1.0]]))
        pool.P[0].copy_(torch.tensor([[[[1.0], [2.0]]], [[[10.0], [20.0]]]]))
    q = torch.tensor([[1.0, 2.0]])
    # q*A_0 = (2, 2): cos with (1, 0) = 2/sqrt(8) = 1/sqrt(2).
    # q*A_1 = (1, -2): cos with (1, 1) = -1/(sqrt(5)*sqrt(2)).
    a0, a1 = 1 / math.sqrt(2), -1 / math.sqrt(10)
    prompt, alpha = pool(q)
    assert torch.allclose(alpha, torch.tensor([[a0, a1]]), atol=1e-6)
    expected = torch.tensor([[[[a0 * 1 + a1 * 10], [a0 * 2 + a1 * 20]]]])
    assert torch.allclose(prompt, expected, atol=1e-5)
    # No softmax: weights need not be positive nor sum to one.
    assert alpha.sum().item() != pytest.approx(1.0)


def test_shapes_tensordict_and_split():
    pool = make_pool(3)
    td = TensorDict({PROMPT_QUERY: torch.randn(4, 5, DQ)}, batch_size=[4, 5])
    out = TensorDictSequential(pool)(td)
    assert out[PROMPT].shape == (4, 5, L, LP, D) and out[PROMPT_WEIGHTS].shape == (4, 5, 3)
    pk, pv = split_prompt(out[PROMPT])
    assert pk.shape == pv.shape == (4, 5, L, LP // 2, D)
    assert torch.equal(torch.cat([pk, pv], dim=-2), out[PROMPT])
    with pytest.raises(ValueError, match="even"):
        split_prompt(torch.zeros(3, 5, D))


def test_bad_inputs():
    pool = make_pool()
    with pytest.raises(ValueError, match=rf"prompt_query.*\[\.\.\., {DQ}\]"):
        pool(torch.randn(2, DQ + 1))
    with pytest.raises(KeyError, match="prompt_query"):
        pool(TensorDict({"x": torch.randn(2, DQ)}, batch_size=[2]))
    with pytest.raises(ValueError, match="unknown mode 'closed'.*open.*scoped"):
        pool.mode = "closed"
    with pytest.raises(ValueError, match="even"):
        PrimitivePromptPool(2, n_layers=1, prompt_length=3, embed_dim=4, query_dim=4)
    with pytest.raises(ValueError, match="n_components"):
        PrimitivePromptPool(0, n_layers=1, prompt_length=2, embed_dim=4, query_dim=4)
    with pytest.raises(ValueError, match="n must be"):
        pool.expand(0)


def test_expand_is_orthogonal_and_seeded():
    pool = PrimitivePromptPool(4, n_layers=2, prompt_length=4, embed_dim=8, query_dim=16)
    pool.expand(3)
    assert pool.chunk_sizes == [4, 3] and pool.num_components == 7
    for plist in (pool.P, pool.K, pool.A):
        rows = flat(plist)
        gram = rows @ rows.T
        off = gram - torch.diag(torch.diag(gram))
        assert off.abs().max() < 1e-5 * gram.diag().max()
    # Per-entry std of the prompts is the requested one.
    assert flat(pool.P).std().item() == pytest.approx(0.02, rel=0.2)
    other = PrimitivePromptPool(4, n_layers=2, prompt_length=4, embed_dim=8, query_dim=16)
    other.expand(3)
    assert all(torch.equal(a, b) for a, b in zip(pool.parameters(), other.parameters()))


def test_orthogonal_rows_warns_when_space_is_full():
    existing = orthogonal_rows(3, 4)
    with pytest.warns(UserWarning, match="exceed dimension 4"):
        rows = orthogonal_rows(2, 4, existing)
    assert torch.allclose(rows.norm(dim=-1), torch.ones(2), atol=1e-5)


def test_gradients_reach_exactly_the_new_chunk():
    pool = make_pool(3)
    pool.expand(2)
    pool.freeze_old()
    assert pool.num_trainable_parameters() == 2 * (L * LP * D + 2 * DQ)
    query = torch.randn(5, DQ)
    prompt, alpha = pool(query)
    (prompt.square().sum() + alpha.sum()).backward()
    for plist in (pool.P, pool.K, pool.A):
        assert plist[0].grad is None
        assert plist[1].grad is not None and plist[1].grad.abs().sum() > 0
    trainable = {n for n, p in pool.named_parameters() if p.requires_grad}
    assert trainable == {"P.1", "K.1", "A.1"}
    with_grad = {n for n, p in pool.named_parameters() if p.grad is not None}
    assert with_grad == trainable
    pool.unfreeze_all()
    assert pool.num_trainable_parameters() == sum(p.numel() for p in pool.parameters())


def test_scoped_mode_reproduces_old_skill_bit_for_bit():
    pool = make_pool(3)
    assert pool.register_skill(0) == 3
    pool.mode = "scoped"
    assert pool.in_keys == [PROMPT_QUERY, SKILL_ID]
    query = torch.randn(4, DQ)
    td = TensorDict({PROMPT_QUERY: query, SKILL_ID: torch.zeros(4, 1, dtype=torch.long)}, batch_size=[4])
    before = pool(td.clone())
    pool.expand(2)
    pool.register_skill(1)
    with torch.no_grad():  # a trained new stage: its components are anything but zero
        pool.P[1].normal_()
        pool.K[1].normal_()
    after = pool(td.clone())
    assert torch.equal(after[PROMPT], before[PROMPT])
    assert torch.equal(after[PROMPT_WEIGHTS][:, :3], before[PROMPT_WEIGHTS])
    assert torch.count_nonzero(after[PROMPT_WEIGHTS][:, 3:]) == 0
    # Mixed batch: skill 1 sees all 5 components, skill 0 still its 3.
    mixed = pool.compute(query, torch.tensor([0, 1, 0, 1]))
    assert torch.equal(mixed[0][[0, 2]], before[PROMPT][[0, 2]])
    pool.mode = "open"
    open_prompt, _ = pool(query)
    # Open mode uses a matmul (fast, batch-dependent rounding): equal up to rounding.
    assert torch.allclose(mixed[0][[1, 3]], open_prompt[[1, 3]], atol=1e-6)
    assert not torch.allclose(open_prompt[0], before[PROMPT][0])  # open mode interferes
    # Instructions work as skills too; unknown skills are a clear error.
    pool.register_skill("press the button")
    pool.mode = "scoped"
    assert torch.allclose(pool.compute(query[:1], ["press the button"])[0], open_prompt[:1], atol=1e-6)
    with pytest.raises(KeyError, match="skill 7 is not registered"):
        pool.compute(query, torch.full((4,), 7))
    with pytest.raises(KeyError, match="skill_id"):
        pool(TensorDict({PROMPT_QUERY: query}, batch_size=[4]))
    # Registering again never widens a skill's scope.
    assert pool.register_skill(0) == 3


def test_state_dict_round_trip_across_expansions():
    pool = make_pool(3, seed=1)
    pool.register_skill(0)
    pool.expand(2)
    pool.register_skill(1)
    pool.expand(2)
    pool.mode = "scoped"
    state = pool.state_dict()
    fresh = make_pool(3, seed=1)  # one chunk only: loading must rebuild three
    fresh.load_state_dict(state)
    assert fresh.chunk_sizes == [3, 2, 2] and fresh.skills == {0: 3, 1: 5} and fresh.mode == "scoped"
    assert all(torch.equal(a, b) for a, b in zip(pool.parameters(), fresh.parameters()))
    query = torch.randn(3, DQ)
    skills = torch.tensor([0, 1, 1])
    assert torch.equal(pool.compute(query, skills)[0], fresh.compute(query, skills)[0])
    # Expanding the reloaded pool draws what the original would have drawn.
    pool.expand(1)
    fresh.expand(1)
    assert torch.equal(pool.P[-1], fresh.P[-1])
    # And a pool with more chunks than the checkpoint shrinks back to it.
    small = make_pool(3, seed=1).state_dict()
    fresh.load_state_dict(small)
    assert fresh.chunk_sizes == [3] and fresh.skills == {}


def test_scoped_by_instruction_in_a_tensordict():
    from ppl_rl.keys import INSTRUCTION

    pool = make_pool(3, scope_key=INSTRUCTION)
    pool.register_skill("grasp the cube")
    pool.expand(2)
    pool.register_skill("press the button")
    pool.mode = "scoped"
    assert pool.in_keys == [PROMPT_QUERY, INSTRUCTION]
    query = torch.randn(2, DQ)
    rows = [
        TensorDict({PROMPT_QUERY: query[i], INSTRUCTION: text}, [])
        for i, text in enumerate(["grasp the cube", "press the button"])
    ]
    out = pool(torch.stack(rows))
    assert torch.equal(out[PROMPT][0], pool.compute(query[:1], ["grasp the cube"])[0][0])
    assert torch.count_nonzero(out[PROMPT_WEIGHTS][0, 3:]) == 0
    assert torch.count_nonzero(out[PROMPT_WEIGHTS][1, 3:]) == 2


def test_mode_per_call_leaves_the_pool_mode_alone():
    pool = make_pool(3)
    pool.register_skill(0)
    pool.expand(2)
    pool.register_skill(1)
    query = torch.randn(4, DQ)
    skills = torch.tensor([0, 0, 1, 1])
    scoped, w = pool.compute(query, skills, mode="scoped")
    assert pool.mode == "open"
    assert torch.count_nonzero(w[:2, 3:]) == 0 and torch.count_nonzero(w[2:, 3:]) > 0
    pool.mode = "scoped"
    assert torch.equal(pool.compute(query, skills)[0], scoped)
    td = TensorDict({PROMPT_QUERY: query}, batch_size=[4])
    open_td = pool(td.clone(), mode="open")  # no skill needed in open mode, whatever pool.mode says
    assert pool.mode == "scoped"
    assert torch.allclose(open_td[PROMPT][2:], scoped[2:], atol=1e-6)
    with pytest.raises(ValueError, match="unknown mode 'closed'"):
        pool.compute(query, skills, mode="closed")


def test_chunks_in_scope():
    pool = make_pool(3)
    pool.register_skill(0)
    pool.expand(2)
    pool.register_skill(1)
    pool.expand(4)
    assert [pool.chunks_in_scope(s) for s in (0, 1)] == [1, 2]
    with pytest.raises(KeyError, match="not registered"):
        pool.chunks_in_scope(5)


def test_own_state_maps_read_only_the_chunk_of_the_skills_own_stage():
    S = 4
    pool = make_pool(3, state_dim=S, state_map_mix="own")
    pool.register_skill(0)
    for skill in (1, 2):
        pool.expand(2)
        pool.register_skill(skill)
    with torch.no_grad():
        for o in pool.O:
            o.normal_()
    query = torch.randn(3, DQ)
    _, alpha, maps = pool.compute_all(query, torch.tensor([0, 1, 2]), mode="scoped")
    bounds = {0: (0, 3), 1: (3, 5), 2: (5, 7)}  # each skill's own chunk, not its whole scope
    for b, (lo, hi) in bounds.items():
        want = torch.einsum("m,mij->ij", alpha[b, lo:hi], pool.O[b])
        assert torch.allclose(maps[b], want, atol=1e-5)
    # Changing an earlier skill's maps leaves a later skill's map alone (and the reverse, by scope).
    before = maps.clone()
    with torch.no_grad():
        pool.O[1].normal_()
    after = pool.compute_all(query, torch.tensor([0, 1, 2]), mode="scoped")[2]
    assert torch.equal(after[[0, 2]], before[[0, 2]]) and not torch.equal(after[1], before[1])
    # Open mode (no skill known): the newest chunk's maps.
    _, a_open, m_open = pool.compute_all(query)
    assert torch.allclose(m_open, torch.einsum("bm,mij->bij", a_open[:, 5:], pool.O[2]), atol=1e-5)
    with pytest.raises(ValueError, match="state_map_mix"):
        make_pool(3, state_dim=S, state_map_mix="all")


def test_state_maps_mix_by_the_weights_and_keep_old_skills_exact():
    S = 5
    pool = make_pool(3, state_dim=S)
    assert pool.out_keys == [PROMPT, PROMPT_WEIGHTS, PROMPT_STATE_MAP]
    query = torch.randn(4, DQ)
    _, _, state_map = pool.compute_all(query)
    assert state_map.shape == (4, S, S) and torch.count_nonzero(state_map) == 0  # zero at creation
    pool.register_skill(0)
    pool.expand(2)
    pool.freeze_old()
    assert {n for n, p in pool.named_parameters() if p.requires_grad} == {"P.1", "K.1", "A.1", "O.1"}
    pool.register_skill(1)
    with torch.no_grad():
        pool.O[0].normal_()
        pool.O[1].normal_()
        pool.P[1].normal_()
    _, alpha, state_map = pool.compute_all(query)
    by_hand = torch.einsum("bm,mij->bij", alpha, torch.cat(list(pool.O)))
    assert torch.allclose(state_map, by_hand, atol=1e-5)
    # Scoped: skill 0's map is built from its own 3 components, whatever chunk 1 holds.
    skills = torch.tensor([0, 1, 0, 1])
    before = pool.compute_all(query, skills, mode="scoped")[2]
    assert torch.allclose(before[0], torch.einsum("m,mij->ij", alpha[0, :3], pool.O[0]), atol=1e-5)
    with torch.no_grad():
        pool.O[1].normal_()
    after = pool.compute_all(query, skills, mode="scoped")[2]
    assert torch.equal(after[[0, 2]], before[[0, 2]]) and not torch.equal(after[[1, 3]], before[[1, 3]])
    # Written into a TensorDict beside the prompt.
    td = pool(TensorDict({PROMPT_QUERY: query}, batch_size=[4]))
    assert td[PROMPT_STATE_MAP].shape == (4, S, S)
    # A pool saved without maps (a pre-training made without them) loads with zero maps.
    plain = make_pool(3)
    plain.expand(2)
    fresh = make_pool(3, state_dim=S)
    fresh.load_state_dict(plain.state_dict())
    assert fresh.chunk_sizes == [3, 2] and all(torch.count_nonzero(o) == 0 for o in fresh.O)
    assert torch.equal(fresh.compute(query)[0], plain.compute(query)[0])
    with pytest.raises(ValueError, match="state_dim must be >= 0"):
        make_pool(3, state_dim=-1)


def test_token_maps_mix_like_state_maps_and_keep_old_skills_exact():
    pool = make_pool(3, state_dim=4, token_dim=D, state_map_mix="own")
    assert pool.out_keys == [PROMPT, PROMPT_WEIGHTS, PROMPT_STATE_MAP, PROMPT_TOKEN_MAP]
    query = torch.randn(3, DQ)
    out = pool.compute_outputs(query)
    assert out[PROMPT_TOKEN_MAP].shape == (3, D, D) and torch.count_nonzero(out[PROMPT_TOKEN_MAP]) == 0
    pool.register_skill(0)
    for skill in (1, 2):
        pool.expand(2)
        pool.freeze_old()
        pool.register_skill(skill)
    assert {n for n, p in pool.named_parameters() if p.requires_grad} == {"P.2", "K.2", "A.2", "O.2", "T.2"}
    with torch.no_grad():
        for t in pool.T:
            t.normal_()
    skills = torch.tensor([0, 1, 2])
    out = pool.compute_outputs(query, skills, mode="scoped")
    for b, (lo, hi) in {0: (0, 3), 1: (3, 5), 2: (5, 7)}.items():  # each skill's own chunk
        want = torch.einsum("m,mij->ij", out[PROMPT_WEIGHTS][b, lo:hi], pool.T[b])
        assert torch.allclose(out[PROMPT_TOKEN_MAP][b], want, atol=1e-5)
    # Training a later chunk leaves the earlier skills' token maps the same bits.
    with torch.no_grad():
        pool.T[2].normal_()
    after = pool.compute_outputs(query, skills, mode="scoped")[PROMPT_TOKEN_MAP]
    assert torch.equal(after[:2], out[PROMPT_TOKEN_MAP][:2]) and not torch.equal(after[2], out[PROMPT_TOKEN_MAP][2])
    # A pool saved without token maps loads with zero ones.
    fresh = make_pool(3, state_dim=4, token_dim=D)
    plain = make_pool(3, state_dim=4)
    plain.expand(2)
    fresh.load_state_dict(plain.state_dict())
    assert fresh.chunk_sizes == [3, 2] and all(torch.count_nonzero(t) == 0 for t in fresh.T)
    with pytest.raises(ValueError, match="token_dim must be >= 0"):
        make_pool(3, token_dim=-1)


def test_weight_deltas_are_own_stage_low_rank_changes_and_keep_old_skills_exact():
    pool = make_pool(3, delta_rank=2, delta_layers=L)
    assert pool.out_keys[-2:] == [PROMPT_DELTA_DOWN, PROMPT_DELTA_UP]
    query = torch.randn(3, DQ)
    out = pool.compute_outputs(query)
    # The first (pre-training) chunk carries none: K = 0, nothing changes.
    assert out[PROMPT_DELTA_DOWN].shape == (3, L, 4, D, 0) and out[PROMPT_DELTA_UP].shape == (3, L, 4, 0, D)
    pool.register_skill(0)
    for skill in (1, 2):
        pool.expand(2)
        pool.freeze_old()
        pool.register_skill(skill)
    assert pool.delta_chunks == [1, 2]
    assert {n for n, p in pool.named_parameters() if p.requires_grad} == {"P.2", "K.2", "A.2", "DA.2", "DB.2"}
    out = pool.compute_outputs(query, torch.tensor([0, 1, 2]), mode="scoped")
    assert torch.count_nonzero(out[PROMPT_DELTA_UP]) == 0  # DB starts at zero: the policy is unchanged
    with torch.no_grad():
        for p in pool.DB.values():
            p.normal_()
    skills = torch.tensor([0, 1, 2])
    out = pool.compute_outputs(query, skills, mode="scoped")
    down, up = out[PROMPT_DELTA_DOWN], out[PROMPT_DELTA_UP]
    assert down.shape == (3, L, 4, D, 4) and up.shape == (3, L, 4, 4, D)
    assert torch.count_nonzero(down[0]) == 0 and torch.count_nonzero(up[0]) == 0  # a pre-training skill
    for b, (lo, hi) in {1: (3, 5), 2: (5, 7)}.items():  # each skill's own chunk, by hand
        alpha = out[PROMPT_WEIGHTS][b, lo:hi]
        want = torch.einsum("m,mltdr,mltre->ltde", alpha, pool.DB[str(b)], pool.DA[str(b)])  # sum alpha DB DA
        got = torch.einsum("ltek,ltkd->ltde", down[b], up[b])
        assert torch.allclose(got, want, atol=1e-5)
    # Training a later chunk leaves the earlier skills' deltas the same bits, in any batch.
    with torch.no_grad():
        pool.DB["2"].normal_()
        pool.DA["2"].normal_()
    after = pool.compute_outputs(query, skills, mode="scoped")
    assert torch.equal(after[PROMPT_DELTA_DOWN][:2], down[:2]) and torch.equal(after[PROMPT_DELTA_UP][:2], up[:2])
    assert not torch.equal(after[PROMPT_DELTA_UP][2], up[2])
    alone = pool.compute_outputs(query[1:2], torch.tensor([1]), mode="scoped")
    assert torch.equal(alone[PROMPT_DELTA_DOWN][0], down[1]) and torch.equal(alone[PROMPT_DELTA_UP][0], up[1])
    # Saved and loaded with its chunks; gradients reach the newest chunk only.
    fresh = make_pool(3, delta_rank=2, delta_layers=L)
    fresh.load_state_dict(pool.state_dict())
    assert fresh.delta_chunks == [1, 2] and torch.equal(fresh.DB["1"], pool.DB["1"])
    pool.freeze_old()
    open_out = pool.compute_outputs(query, mode="open")
    (open_out[PROMPT_DELTA_DOWN].sum() + open_out[PROMPT_DELTA_UP].sum()).backward()
    assert pool.DA["1"].grad is None and pool.DA["2"].grad is not None and pool.DB["2"].grad is not None
    with pytest.raises(ValueError, match="delta_rank and delta_layers"):
        make_pool(3, delta_rank=2)
    with pytest.raises(ValueError, match="delta_mix must be one of"):
        make_pool(3, delta_rank=2, delta_layers=L, delta_mix="sum")
    with pytest.raises(ValueError, match="same size"):
        pool.expand(3)


def test_mean_mixed_weight_deltas_are_the_stages_fixed_change_whatever_the_query():
    # delta_mix="mean": a stage's change is the mean of its components' DB DA, the same for every
    # query (the prompts are still mixed by alpha), and old skills keep theirs.
    pool = make_pool(3, delta_rank=2, delta_layers=L, delta_mix="mean")
    pool.register_skill(0)
    for skill in (1, 2):
        pool.expand(2)
        pool.freeze_old()
        pool.register_skill(skill)
    with torch.no_grad():
        for p in pool.DB.values():
            p.normal_()
    skills = torch.tensor([1, 1, 2])
    out = pool.compute_outputs(torch.randn(3, DQ), skills, mode="scoped")
    other = pool.compute_outputs(torch.randn(3, DQ), skills, mode="scoped")
    got = torch.einsum("bltek,bltkd->bltde", out[PROMPT_DELTA_DOWN], out[PROMPT_DELTA_UP])
    for b, chunk in enumerate(("1", "1", "2")):
        want = torch.einsum("mltdr,mltre->ltde", pool.DB[chunk], pool.DA[chunk]) / 2
        assert torch.allclose(got[b], want, atol=1e-5)
    assert torch.equal(other[PROMPT_DELTA_DOWN], out[PROMPT_DELTA_DOWN])  # no query dependence
    assert not torch.equal(other[PROMPT], out[PROMPT])  # the prompts still follow the query
    assert "delta_mix='mean'" in pool.extra_repr()
