"""Task-specific LoRA adapters: isolation between tasks and from the backbone."""

from __future__ import annotations

import pytest
import torch

from ppl_rl.modules.lora import TaskLoRA
from ppl_rl.modules.transformer import PromptDiT


def _inputs():
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(4, 16, 4, generator=g),
        torch.randint(0, 100, (4,), generator=g),
        torch.randn(4, 3, 32, generator=g),
    )


def _train(model, lora, steps=5):
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-2)
    x, t, cond = _inputs()
    for _ in range(steps):
        opt.zero_grad()
        model(x, t, cond).square().mean().backward()
        opt.step()


def test_adapters_are_isolated():
    dit = PromptDiT(action_dim=4, horizon=16, n_cond_tokens=3, embed_dim=32, n_layers=2, dropout=0.0)
    x, t, cond = _inputs()
    plain = dit(x, t, cond).detach()
    backbone = {n: p.detach().clone() for n, p in dit.named_parameters()}

    lora = TaskLoRA(dit, rank=8)
    lora.add_adapter("task_a")
    # 2 layers x 2 attentions x 4 projections, A and B each.
    assert len(lora.adapter_parameters("task_a")) == 2 * 2 * 4 * 2
    assert torch.equal(dit(x, t, cond), plain)  # B starts at zero
    _train(dit, lora)
    out_a = dit(x, t, cond).detach()
    assert not torch.allclose(out_a, plain)
    state_a = lora.adapter_state_dict("task_a")

    lora.add_adapter("task_b")
    trainable = {n for n, p in dit.named_parameters() if p.requires_grad}
    assert trainable == set(lora.adapter_parameters("task_b"))
    x2, t2, cond2 = _inputs()
    dit.zero_grad(set_to_none=True)
    dit(x2, t2, cond2).square().mean().backward()
    for n, p in dit.named_parameters():
        assert (p.grad is not None) == (n in trainable), n
    dit.zero_grad(set_to_none=True)
    _train(dit, lora)

    for n, v in lora.adapter_state_dict("task_a").items():
        assert torch.equal(v, state_a[n])
    for n, p in dit.named_parameters():
        if "lora_" not in n:
            assert torch.equal(p, backbone[n.replace(".base_layer", "")]), n
    lora.set_adapter("task_a", trainable=False)
    assert not any(p.requires_grad for p in dit.parameters())
    assert torch.equal(dit(x, t, cond), out_a)  # bit-identical


def test_adapter_errors():
    dit = PromptDiT(action_dim=4, horizon=16, n_cond_tokens=3, embed_dim=32, n_layers=1)
    lora = TaskLoRA(dit)
    lora.add_adapter("a")
    with pytest.raises(ValueError, match="already exists"):
        lora.add_adapter("a")
    with pytest.raises(KeyError, match="unknown adapter"):
        lora.set_adapter("b")
    assert lora.num_parameters("a") == 2 * 4 * 2 * 8 * 32


def test_use_switches_between_backbone_and_adapters():
    dit = PromptDiT(action_dim=4, horizon=16, n_cond_tokens=3, embed_dim=32, n_layers=2, dropout=0.0)
    x, t, cond = _inputs()
    plain = dit(x, t, cond).detach()
    lora = TaskLoRA(dit, rank=4)
    lora.add_adapter("task_a")
    _train(dit, lora)
    out_a = dit(x, t, cond).detach()
    lora.use(None)  # the bare backbone: bit for bit what it computed before any adapter
    assert lora.active_adapter is None and torch.equal(dit(x, t, cond), plain)
    lora.use("not_an_adapter")  # a skill learned without adapter runs on the backbone too
    assert torch.equal(dit(x, t, cond), plain)
    lora.use("task_a")
    assert torch.equal(dit(x, t, cond), out_a)
    assert not any(p.requires_grad for p in dit.parameters())
    lora.use("task_a", trainable=True)
    assert {n for n, p in dit.named_parameters() if p.requires_grad} == set(lora.adapter_parameters("task_a"))


def test_tensors_used_by_names_the_backbone_and_one_adapter():
    dit = PromptDiT(action_dim=4, horizon=16, n_cond_tokens=3, embed_dim=32, n_layers=1, dropout=0.0)
    bare = set(dit.state_dict())
    lora = TaskLoRA(dit, rank=4)
    lora.add_adapter("task_a")
    lora.add_adapter("task_b")
    named = list(dit.state_dict().items())
    assert {n for n, _ in lora.tensors_used_by(named, None)} == bare
    used_a = {n for n, _ in lora.tensors_used_by(named, "task_a")}
    assert used_a - bare == {n.replace(".base_layer.", ".") for n in lora.adapter_parameters("task_a")}
    assert not any(".task_b." in n for n in used_a)


def test_task_names_that_are_not_identifiers_get_adapters_of_their_own():
    # Meta-World's skill names ("door-open-v3") are not Python identifiers; peft's adapter names
    # must be. Each such name gets its own adapter, trained and used under the task's name.
    dit = PromptDiT(action_dim=4, horizon=16, n_cond_tokens=3, embed_dim=32, n_layers=2, dropout=0.0)
    x, t, cond = _inputs()
    lora = TaskLoRA(dit, rank=8)
    lora.add_adapter("door-open-v3")
    assert lora.adapters == ["door-open-v3"]
    assert len(lora.adapter_parameters("door-open-v3")) == 2 * 2 * 4 * 2
    _train(dit, lora)
    after_a = dit(x, t, cond).detach()
    lora.add_adapter("window-open-v3")
    _train(dit, lora)
    lora.use("door-open-v3")
    assert torch.equal(dit(x, t, cond), after_a)
    used = {n for n, _ in lora.tensors_used_by(dit.named_parameters(), "door-open-v3")}
    assert used >= {n.replace(".base_layer.", ".") for n in lora.adapter_parameters("door-open-v3")}
    assert not used & {n.replace(".base_layer.", ".") for n in lora.adapter_parameters("window-open-v3")}
    with pytest.raises(ValueError, match="would be stored as 'door_open_v3'"):
        lora.add_adapter("door_open_v3")
