"""Prefix-prompt self-attention and cross-attention against explicit references."""

from __future__ import annotations

import math

import pytest
import torch

from ppl_rl.modules.attention import CrossAttention, PrefixSelfAttention, prefix_causal_mask

D, H, T = 32, 4, 16


def _heads(x: torch.Tensor) -> torch.Tensor:
    b, n, _ = x.shape
    return x.view(b, n, H, D // H).transpose(1, 2)


def _reference(attn: PrefixSelfAttention, x: torch.Tensor, prompt: torch.Tensor | None) -> torch.Tensor:
    """Explicit concatenation of the prompt halves to the key/value inputs + manual softmax."""
    k_in, v_in = x, x
    n_prefix = 0
    if prompt is not None and prompt.shape[1] > 0:
        n_prefix = prompt.shape[1] // 2
        k_in = torch.cat([prompt[:, :n_prefix], x], dim=1)
        v_in = torch.cat([prompt[:, n_prefix:], x], dim=1)
    q, k, v = _heads(attn.q_proj(x)), _heads(attn.k_proj(k_in)), _heads(attn.v_proj(v_in))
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


def test_prefix_attention_matches_manual_reference(attn):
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
    prompt2[:, 0] += 1.0  # a key prefix row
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
