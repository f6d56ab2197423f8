"""PromptDiT: shapes, per-chunk condition cache, prompts, MoE feed-forward."""

from __future__ import annotations

import copy

import pytest
import torch

from ppl_rl.modules.moe import MoEFeedForward
from ppl_rl.modules.transformer import PromptDiT

A, T, TC, D, L = 4, 16, 3, 32, 2


def _dit(**kw) -> PromptDiT:
    return PromptDiT(
        action_dim=A, horizon=T, n_cond_tokens=TC, embed_dim=D, n_layers=L, n_heads=4, **kw
    ).eval()


def _inputs(b: int = 3):
    return torch.randn(b, T, A), torch.randint(0, 100, (b,)), torch.randn(b, TC, D), torch.randn(b, L, 8, D)


@pytest.mark.parametrize("with_prompt", [False, True])
def test_cache_path_equals_uncached_path(with_prompt):
    dit = _dit()
    x, t, cond, prompt = _inputs()
    prompt = prompt if with_prompt else None
    ref = dit(x, t, cond, prompt)
    assert ref.shape == (3, T, A)
    cache = dit.encode_condition(cond, prompt)
    assert torch.allclose(dit.denoise(x, t, cache), ref, atol=1e-5)
    # The same cache serves other steps and samples of the chunk.
    x2, t2 = torch.randn_like(x), torch.tensor(5)
    assert torch.allclose(dit.denoise(x2, t2, cache), dit(x2, t2, cond, prompt), atol=1e-5)


def test_precomputed_step_table_equals_per_step_projection():
    dit = _dit()
    x, _, cond, prompt = _inputs()
    steps = torch.tensor([90, 50, 0])
    cache = dit.precompute_steps(dit.encode_condition(cond, prompt), steps)
    assert sorted(cache.step_kv) == [0, 50, 90]
    for t in steps:
        assert torch.allclose(dit.denoise(x, t, cache), dit(x, t, cond, prompt), atol=1e-5)
    # A step outside the table falls back to the per-step projection.
    assert torch.allclose(dit.denoise(x, torch.tensor(7), cache), dit(x, 7, cond, prompt), atol=1e-5)


def test_prompt_changes_output_and_gets_gradient():
    dit = _dit()
    x, t, cond, prompt = _inputs()
    prompt.requires_grad_(True)
    out = dit(x, t, cond, prompt)
    assert not torch.allclose(out, dit(x, t, cond), atol=1e-4)
    assert torch.allclose(dit(x, t, cond, prompt[:, :, :0]), dit(x, t, cond), atol=1e-6)
    out.square().sum().backward()
    assert prompt.grad is not None and prompt.grad.abs().sum() > 0


def test_bad_shapes_raise():
    dit = _dit()
    x, t, cond, prompt = _inputs()
    with pytest.raises(ValueError, match="cond"):
        dit(x, t, cond[:, :2], prompt)
    with pytest.raises(ValueError, match="n_layers"):
        dit(x, t, cond, prompt[:, :1])
    with pytest.raises(ValueError, match="noisy action"):
        dit(x[:, :8], t, cond)
    with pytest.raises(ValueError, match="cache"):
        dit.denoise(x[:2], t[:2], dit.encode_condition(cond))
    with pytest.raises(ValueError, match="ffn"):
        _dit(ffn="conv")


def test_moe_feed_forward_swaps_in_and_reports_balance_loss():
    dit = _dit(ffn="moe", n_experts=4, moe_top_k=2)
    assert all(isinstance(layer.ffn, MoEFeedForward) for layer in dit.layers)
    assert _dit().moe_balance_loss() is None
    x, t, cond, prompt = _inputs()
    cache = dit.encode_condition(cond, prompt)
    assert torch.allclose(dit.denoise(x, t, cache), dit(x, t, cond, prompt), atol=1e-5)
    balance = dit.moe_balance_loss()
    assert balance.shape == () and balance >= 1.0 - 1e-5  # 1 is the minimum (uniform load)


def test_entity_state_encoder_reads_every_entity_with_the_same_weights():
    from ppl_rl.modules.encoders import EntityStateEncoder

    torch.manual_seed(0)
    enc = EntityStateEncoder(7, [(0, 1, 2), (3, 4, 5), (6,)], 16)
    x = torch.randn(3, 2, 7)
    out = enc(x)
    assert out.shape == (3, 2 * 3, 16)
    # Token order: step-major, entity-minor. Two entities with equal features and equal type
    # embeddings give equal tokens: the encoder itself is shared.
    with torch.no_grad():
        enc.type_emb[1] = enc.type_emb[0]
    x[..., 3:6] = x[..., 0:3]
    out = enc(x)
    torch.testing.assert_close(out[:, 0], out[:, 1])
    # A narrower entity is zero-padded: its missing inputs do not read other dimensions.
    y = x.clone()
    y[..., 0:6] += 1.0
    torch.testing.assert_close(enc(y)[:, 2], enc(x)[:, 2])
    with pytest.raises(ValueError, match=r"entity dimensions must lie in \[0, 7\)"):
        EntityStateEncoder(7, [(0, 7)], 16)


def test_condition_layers_take_the_first_prompts_and_keep_the_cache_exact():
    dit = _dit(n_cond_layers=1)
    assert dit.n_prompt_layers == L + 1 and len(dit.cond_layers) == 1
    x, t, cond, _ = _inputs()
    prompt = torch.randn(3, L + 1, 8, D)
    ref = dit(x, t, cond, prompt)
    cache = dit.encode_condition(cond, prompt)
    assert torch.allclose(dit.denoise(x, t, cache), ref, atol=1e-5)
    # The condition layer's prompt changes the condition tokens, so the output...
    other = prompt.clone()
    other[:, 0] = torch.randn(3, 8, D)
    assert not torch.allclose(dit(x, t, cond, other), ref, atol=1e-4)
    # ...and only through them: the decoder's prompt-KV cache does not see it.
    assert torch.equal(dit.encode_condition(cond, other).prompt_kv[0][0], cache.prompt_kv[0][0])
    with pytest.raises(ValueError, match=r"n_cond_layers \+ n_layers=3"):
        dit(x, t, cond, prompt[:, :L])
    with pytest.raises(ValueError, match="n_cond_layers"):
        _dit(n_cond_layers=-1)
    with pytest.raises(ValueError, match="prompt_targets='self'"):
        _dit(n_cond_layers=1, prompt_targets="self_cross")


def test_no_condition_layers_is_the_plain_model_to_the_bit():
    torch.manual_seed(0)
    plain = _dit()
    torch.manual_seed(0)
    zero = _dit(n_cond_layers=0)
    x, t, cond, prompt = _inputs()
    assert torch.equal(plain(x, t, cond, prompt), zero(x, t, cond, prompt))
    assert [n for n, _ in plain.named_parameters()] == [n for n, _ in zero.named_parameters()]


@pytest.mark.parametrize("placement", ["pre_proj", "post_proj"])
def test_a_weight_delta_is_the_layer_with_changed_projections(placement):
    # (down, up) per sample = the self-attention projections W + up^T down^T: the same as a copy of
    # the model whose weights carry that change, in the uncached and the cached path.
    torch.manual_seed(0)
    dit = _dit(prompt_placement=placement)
    x, t, cond, prompt = _inputs(2)
    k = 3
    down, up = torch.randn(2, L, 4, D, k) * 0.1, torch.randn(2, L, 4, k, D) * 0.1
    empty = (torch.zeros(2, L, 4, D, 0), torch.zeros(2, L, 4, 0, D))
    assert torch.equal(dit(x, t, cond, prompt, delta=empty), dit(x, t, cond, prompt))  # K = 0: no change
    got = dit(x, t, cond, prompt, delta=(down, up))
    cache = dit.encode_condition(cond, prompt, (down, up))
    assert torch.allclose(dit.denoise(x, t, cache), got, atol=1e-5)
    for b in range(2):
        changed = copy.deepcopy(dit)
        with torch.no_grad():
            for i, layer in enumerate(changed.layers):
                for j, name in enumerate(("q_proj", "k_proj", "v_proj", "out_proj")):
                    getattr(layer.self_attn, name).weight += (down[b, i, j] @ up[b, i, j]).T
        want = changed(x[b:b + 1], t[b:b + 1], cond[b:b + 1], prompt[b:b + 1])
        assert torch.allclose(got[b:b + 1], want, atol=1e-5)
    assert not torch.allclose(got, dit(x, t, cond, prompt), atol=1e-3)
    with pytest.raises(ValueError, match="weight delta must be"):
        dit(x, t, cond, prompt, delta=(down[:, :1], up[:, :1]))
