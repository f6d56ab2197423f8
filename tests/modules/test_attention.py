"""Prefix-prompt self-attention and cross-attention against explicit references."""

from __future__ import annotations

import math

import pytest
import torch

from ppl_rl.modules.attention import (
    PROMPT_PLACEMENTS,
    CrossAttention,
    PrefixSelfAttention,
    prefix_causal_mask,
    projection_rms,
)

D, H, T = 32, 4, 16


def _heads(x: torch.Tensor) -> torch.Tensor:
    b, n, _ = x.shape
    return x.view(b, n, H, D // H).transpose(1, 2)


def _reference(attn: PrefixSelfAttention, x: torch.Tensor, prompt: torch.Tensor | None) -> torch.Tensor:
    """Explicit concatenation + manual softmax: the prompt halves (layer-normed for ``pre_proj``)
    joined to the key/value inputs before the projections, or (``post_proj``) the raw halves
    joined to the projected keys/values."""
    k_in, v_in = x, x
    n_prefix = 0
    placement = attn.prompt_placement
    if prompt is not None and prompt.shape[1] > 0 and placement != "post_proj":
        n_prefix = prompt.shape[1] // 2
        p = torch.nn.functional.layer_norm(prompt, (D,), attn.prompt_norm.weight, attn.prompt_norm.bias) \
            if placement == "pre_proj" else prompt
        k_in = torch.cat([p[:, :n_prefix], x], dim=1)
        v_in = torch.cat([p[:, n_prefix:], x], dim=1)
    q, k, v = _heads(attn.q_proj(x)), _heads(attn.k_proj(k_in)), _heads(attn.v_proj(v_in))
    if prompt is not None and prompt.shape[1] > 0 and placement == "post_proj":
        n_prefix = prompt.shape[1] // 2
        k = torch.cat([_heads(prompt[:, :n_prefix]), k], dim=2)
        v = torch.cat([_heads(prompt[:, n_prefix:]), v], dim=2)
    scores = q @ k.transpose(-1, -2) / math.sqrt(D // H)
    t = x.shape[1]
    allowed = torch.zeros(t, n_prefix + t, dtype=torch.bool)
    for i in range(t):
        allowed[i, :n_prefix] = True
        allowed[i, n_prefix : n_prefix + i + 1] = True
    probs = scores.masked_fill(~allowed, float("-inf")).softmax(-1)
    out = (probs @ v).transpose(1, 2).reshape(x.shape[0], t, D)
    return attn.out_proj(out)


@pytest.fixture
def attn() -> PrefixSelfAttention:
    return PrefixSelfAttention(D, H).eval()


def test_empty_prompt_equals_plain_attention(attn):
    x = torch.randn(3, T, D)
    plain = _reference(attn, x, None)
    for prompt in (None, torch.zeros(3, 0, D)):
        assert torch.allclose(attn(x, prompt), plain, atol=1e-5)


@pytest.mark.parametrize("placement", PROMPT_PLACEMENTS)
def test_prefix_attention_matches_manual_reference(placement):
    attn = PrefixSelfAttention(D, H, prompt_placement=placement).eval()
    if attn.prompt_norm is not None:  # a trained norm, not the identity affine
        torch.nn.init.normal_(attn.prompt_norm.weight)
        torch.nn.init.normal_(attn.prompt_norm.bias)
    x, prompt = torch.randn(3, T, D), torch.randn(3, 8, D)
    out = attn(x, prompt)
    assert out.shape == x.shape
    assert torch.allclose(out, _reference(attn, x, prompt), atol=1e-5)
    # The prompt changes the output, and the cached projection gives the same result.
    assert not torch.allclose(out, attn(x), atol=1e-3)
    assert torch.allclose(attn(x, prompt_kv=attn.project_prompt(prompt)), out, atol=1e-6)


def test_prompt_batch_one_broadcasts(attn):
    x, prompt = torch.randn(3, T, D), torch.randn(1, 8, D)
    assert torch.allclose(attn(x, prompt), attn(x, prompt.expand(3, -1, -1)), atol=1e-6)


def test_mask_every_token_sees_all_prefix_tokens():
    mask = prefix_causal_mask(T, 4)
    assert mask.shape == (T, 4 + T)
    assert mask[:, :4].all()
    assert torch.equal(mask[:, 4:], torch.ones(T, T, dtype=torch.bool).tril())
    assert prefix_causal_mask(T, 4, causal=False).all()


def test_first_token_depends_on_prompt_but_not_on_later_tokens(attn):
    x, prompt = torch.randn(1, T, D), torch.randn(1, 8, D)
    x2 = x.clone()
    x2[:, 1:] += 1.0
    out, out2 = attn(x, prompt), attn(x2, prompt)
    assert torch.allclose(out[:, 0], out2[:, 0], atol=1e-6)  # causal
    prompt2 = prompt.clone()
    prompt2[:, 0] += torch.randn(D)  # a key prefix row (not a constant shift: the norm removes those)
    assert not torch.allclose(attn(x, prompt2)[:, 0], out[:, 0], atol=1e-4)  # sees the prefix


def test_bad_prompts_raise(attn):
    x = torch.randn(2, T, D)
    with pytest.raises(ValueError, match="even"):
        attn(x, torch.randn(2, 7, D))
    with pytest.raises(ValueError, match="layer prompt"):
        attn(x, torch.randn(2, 8, D + 1))
    with pytest.raises(ValueError, match="divisible"):
        PrefixSelfAttention(30, 4)


def test_cross_attention_matches_manual_reference():
    attn = CrossAttention(D, H).eval()
    x, mem = torch.randn(2, T, D), torch.randn(2, 5, D)
    q, k, v = _heads(attn.q_proj(x)), _heads(attn.k_proj(mem)), _heads(attn.v_proj(mem))
    ref = ((q @ k.transpose(-1, -2) / math.sqrt(D // H)).softmax(-1) @ v).transpose(1, 2).reshape(2, T, D)
    assert torch.allclose(attn(x, mem), attn.out_proj(ref), atol=1e-5)
    assert torch.allclose(attn(x, memory_kv=attn.project_memory(mem)), attn(x, mem), atol=1e-6)


@pytest.mark.parametrize("placement", PROMPT_PLACEMENTS)
def test_cross_attention_prefix_matches_explicit_concatenation(placement):
    attn = CrossAttention(D, H, prompt_placement=placement, with_prompt=True).eval()
    x, mem, prompt = torch.randn(2, T, D), torch.randn(2, 5, D), torch.randn(2, 6, D)
    half = 3
    if placement == "post_proj":
        k = torch.cat([_heads(prompt[:, :half]), _heads(attn.k_proj(mem))], dim=2)
        v = torch.cat([_heads(prompt[:, half:]), _heads(attn.v_proj(mem))], dim=2)
    else:
        p = attn.prompt_norm(prompt) if placement == "pre_proj" else prompt
        k = _heads(attn.k_proj(torch.cat([p[:, :half], mem], dim=1)))
        v = _heads(attn.v_proj(torch.cat([p[:, half:], mem], dim=1)))
    q = _heads(attn.q_proj(x))
    ref = ((q @ k.transpose(-1, -2) / math.sqrt(D // H)).softmax(-1) @ v).transpose(1, 2).reshape(2, T, D)
    out = attn(x, mem, prompt_kv=attn.project_prompt(prompt))
    assert torch.allclose(out, attn.out_proj(ref), atol=1e-5)
    assert not torch.allclose(out, attn(x, mem), atol=1e-3)
    with pytest.raises(ValueError, match="without prompts"):
        CrossAttention(D, H).project_prompt(prompt)


def test_projection_rms_is_the_scale_of_projected_unit_tokens():
    lin = torch.nn.Linear(64, 64)
    torch.nn.init.normal_(lin.weight, std=0.02)
    torch.nn.init.zeros_(lin.bias)
    measured = lin(torch.randn(20000, 64)).square().mean().sqrt().item()
    assert projection_rms(lin) == pytest.approx(measured, rel=0.03)
    assert projection_rms(lin) == pytest.approx(0.02 * 64**0.5, rel=0.1)
