"""The baselines beside PPL: mixture of experts, sequential fine-tuning, experience replay, LoRA."""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from torch import nn

from ppl_rl.lifelong.strategies.base import MultitaskStrategy, ParamGroups, Strategy, TrainingData
from ppl_rl.modules.actor import DiffusionPolicy
from ppl_rl.modules.lora import DEFAULT_LORA_TARGETS, TaskLoRA
from ppl_rl.seeds import REPLAY_SEED_FACTOR

if TYPE_CHECKING:
    from ppl_rl.data.dataset import DemoDataset


class MoEStrategy(MultitaskStrategy):
    """Multi-task diffusion transformer whose feed-forwards are top-k routed experts."""

    name = "moe"
    pretrain_family = "moe"
    ffn = "moe"


class SequentialStrategy(Strategy):
    """Fine-tunes the whole backbone on each new skill, with no access to earlier data."""

    name = "sequential"
    lifelong = True

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: TrainingData | None = None) -> ParamGroups:
        groups = self.setup_pretrain()
        for g in groups:
            g["lr"] = self.lifelong_lr()
        return groups


class ERStrategy(SequentialStrategy):
    """Sequential fine-tuning mixed with bounded per-skill replay buffers of earlier skills."""

    name = "er"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        #: One bounded in-memory buffer per learned skill, in learning order.
        self.replay: list[DemoDataset] = []

    def learned(self, datasets: Sequence[DemoDataset]) -> None:
        from ppl_rl.data.dataset import make_replay_subset

        b = self.cfg.baseline
        self.replay += [make_replay_subset(d, b.er_episodes_per_skill, seed=self.cfg.seed) for d in datasets]

    def stage_facts(self) -> dict[str, Any]:
        return {"replay_bytes": int(sum(r.nbytes() for r in self.replay))}

    def train_data(self, stage: int, skill: str, current: DemoDataset) -> TrainingData:
        from ppl_rl.data.dataset import MultiSkillDataset

        earlier = self.replay
        if not earlier:
            return current
        frac = self.cfg.baseline.er_replay_fraction
        weights = [1.0 - frac] + [frac / len(earlier)] * len(earlier)
        # The replay buffers serve every later stage: reseeded per stage, so that a stage's batches
        # do not depend on the stages before it (nor on where a resumed run restarted).
        return MultiSkillDataset.from_datasets([current, *earlier], weights=weights,
                                               seed=self.cfg.seed * REPLAY_SEED_FACTOR + stage,
                                               reseed_datasets=True)


class LoRAStrategy(Strategy):
    """TAIL-style task-specific LoRA adapters on the attention projections.

    Pre-training trains the backbone (no adapter). Each lifelong skill gets its own adapter; only
    that adapter trains. At test time the skill's adapter is selected (pre-training skills run
    on the bare backbone), as TAIL does with known task identity.
    """

    name = "lora"
    lifelong = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lora = lora_adapters(self.policy, self.cfg.baseline.lora_targets, self.cfg.baseline.lora_rank)
        self._training_skill: str | None = None

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: TrainingData | None = None) -> ParamGroups:
        self.modules.requires_grad_(False)  # encoders too, not only the transformer
        self.lora.add_adapter(skill)  # only the new adapter trains
        self._training_skill = skill
        params = list(self.lora.adapter_parameters(skill).values())
        return [{"params": params, "lr": self.lifelong_lr()}]

    def eval_policy(self, text_module, skill, skill_id, mode="open", seed=None):
        # The adapter being trained stays trainable (evaluation of FWT checkpoints mid-stage).
        self.lora.use(skill, trainable=skill == self._training_skill)
        return super().eval_policy(text_module, skill, skill_id, mode, seed)

    def structure(self) -> dict[str, Any]:
        return {"adapters": list(self.lora.adapters)}

    def _fingerprint_tensors(self, skill: str, skill_id: int, mode: str):
        # A skill's policy reads the backbone and its own adapter only (none for pre-training skills).
        yield from self.lora.tensors_used_by(super()._fingerprint_tensors(skill, skill_id, mode), skill)


def lora_adapters(policy: DiffusionPolicy, targets: str, rank: int) -> TaskLoRA:
    """The :class:`TaskLoRA` of ``baseline.lora_targets=targets`` over ``policy``.

    ``attention`` adapts the transformer's attention projections (:data:`DEFAULT_LORA_TARGETS`,
    injected into ``policy.model`` as before the setting existed, so parameter names and
    fingerprints are unchanged); the wider sets adapt the named linear layers of the whole policy.
    """
    if targets == "attention":
        return TaskLoRA(policy.model, rank=rank)
    linear = [name for name, m in policy.named_modules() if isinstance(m, nn.Linear)]
    if targets == "attention_ffn":
        linear = [n for n in linear if re.fullmatch(DEFAULT_LORA_TARGETS, n) or re.fullmatch(r".*layers\.\d+\.ffn\..*", n)]
    pattern = "|".join(re.escape(n) for n in linear)
    return TaskLoRA(policy, rank=rank, target_modules=f"^({pattern})$")

