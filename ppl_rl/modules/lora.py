"""Task-specific LoRA adapters on the attention projections (the TAIL-style baseline).

Every new skill gets its own named LoRA adapter (rank 8 by default) on the query, key, value and
output projections of the self- and cross-attention of every transformer layer; the backbone and
all other adapters stay frozen, so learning skill ``k`` cannot change what skills ``< k`` compute
with their own adapters. Adapters are injected with ``peft.inject_adapter_in_model`` (which works on
any ``nn.Module`` whose ``nn.Linear`` names match ``target_modules``) and switched with
``peft.functional.set_adapter``; :meth:`TaskLoRA.use_backbone` switches them all off. ``peft`` is imported when :class:`TaskLoRA` is built, since it
takes seconds to import.
"""

from __future__ import annotations

import re
import warnings

from torch import Tensor, nn

__all__ = ["DEFAULT_LORA_TARGETS", "TaskLoRA"]

#: Regex (matched against full module names by peft) of the attention projections of PromptDiT.
DEFAULT_LORA_TARGETS = r".*layers\.\d+\.(self_attn|cross_attn)\.(q_proj|k_proj|v_proj|out_proj)"


class TaskLoRA:
    """Named per-task LoRA adapters injected into a model in place.

    Args:
        model: the module to adapt (a :class:`~ppl_rl.modules.actor.DiffusionPolicy` or a
            :class:`~ppl_rl.modules.transformer.PromptDiT`); modified in place.
        rank: LoRA rank. Defaults to 8.
        alpha: LoRA scaling numerator (``scale = alpha / rank``). Defaults to 16.
        dropout: LoRA dropout. Defaults to 0.
        target_modules: regex of the module names to adapt. Defaults to
            :data:`DEFAULT_LORA_TARGETS`.

    Example:
        >>> from ppl_rl.modules.transformer import PromptDiT
        >>> dit = PromptDiT(action_dim=4, horizon=16, n_cond_tokens=2, embed_dim=32, n_layers=2)
        >>> lora = TaskLoRA(dit)
        >>> lora.add_adapter("grasp_banana")  # frozen backbone, only this adapter trains
        >>> lora.active_adapter
        'grasp_banana'
    """

    def __init__(
        self,
        model: nn.Module,
        rank: int = 8,
        alpha: float = 16.0,
        dropout: float = 0.0,
        target_modules: str = DEFAULT_LORA_TARGETS,
    ) -> None:
        try:
            import peft  # noqa: F401
        except ImportError as err:  # pragma: no cover - peft is a core dependency
            raise ImportError("TaskLoRA needs `peft` (pip install peft)") from err
        self.model = model
        self.rank = rank
        self.alpha = alpha
        self.dropout = dropout
        self.target_modules = target_modules
        self.adapters: list[str] = []
        self.active_adapter: str | None = None
        # peft names adapters inside parameter names, so they must be identifiers; a task name
        # such as Meta-World's "door-open-v3" is stored under "door_open_v3".
        self._keys: dict[str, str] = {}

    @staticmethod
    def adapter_key(task_name: str) -> str:
        """The identifier under which ``task_name``'s adapter is stored (its name if it is one)."""
        key = re.sub(r"\W", "_", task_name)
        return key if key.isidentifier() else f"_{key}"

    def add_adapter(self, task_name: str, activate: bool = True) -> None:
        """Inject a new adapter named ``task_name`` (B initialised at zero: outputs unchanged).

        Args:
            task_name: adapter name (e.g. the skill name); must be new. A name that is not a
                Python identifier is stored under :meth:`adapter_key`, which must be new too.
            activate: make it the active, only trainable adapter. Defaults to ``True``.
        """
        from peft import LoraConfig, inject_adapter_in_model

        if task_name in self.adapters:
            raise ValueError(f"adapter {task_name!r} already exists; adapters: {self.adapters}")
        key = self.adapter_key(task_name)
        clash = [t for t, k in self._keys.items() if k == key]
        if clash:
            raise ValueError(f"adapter {task_name!r} would be stored as {key!r}, the name of adapter "
                             f"{clash[0]!r}'s; rename one of the two skills")
        config = LoraConfig(
            r=self.rank, lora_alpha=self.alpha, lora_dropout=self.dropout, target_modules=self.target_modules
        )
        with warnings.catch_warnings():
            # peft warns that a second adapter is being added: that is the point here.
            warnings.filterwarnings("ignore", message=".*multiple adapters.*")
            inject_adapter_in_model(config, self.model, adapter_name=key)
        self.adapters.append(task_name)
        self._keys[task_name] = key
        if activate:
            self.set_adapter(task_name)
        elif self.active_adapter is not None:
            self.set_adapter(self.active_adapter, trainable=False)

    def set_adapter(self, task_name: str, trainable: bool = True) -> None:
        """Make ``task_name`` the adapter used in forward passes.

        Everything except this adapter's LoRA weights is frozen; with ``trainable=False`` the
        adapter is frozen too (evaluation of an old skill).
        """
        from peft.functional import set_adapter

        from peft.tuners.tuners_utils import BaseTunerLayer

        if task_name not in self.adapters:
            raise KeyError(f"unknown adapter {task_name!r}; adapters: {self.adapters}")
        self.model.requires_grad_(False)
        for m in self.model.modules():  # after use_backbone
            if isinstance(m, BaseTunerLayer):
                m.enable_adapters(True)
        set_adapter(self.model, self._keys[task_name], inference_mode=not trainable)
        self.active_adapter = task_name

    def use_backbone(self) -> None:
        """Run the bare backbone: every adapter is switched off (and frozen with the backbone).

        A disabled peft wrapper computes exactly its base layer; :meth:`set_adapter` switches the
        adapters back on. Skills learned before any adapter (pre-training skills) run this way.
        """
        from peft.tuners.tuners_utils import BaseTunerLayer

        self.model.requires_grad_(False)
        for m in self.model.modules():
            if isinstance(m, BaseTunerLayer):
                m.enable_adapters(False)
        self.active_adapter = None

    def use(self, task_name: str | None, trainable: bool = False) -> None:
        """Compute as ``task_name``'s policy: its adapter, or the bare backbone for ``None`` or a
        task without adapter."""
        if task_name is None or task_name not in self.adapters:
            self.use_backbone()
        else:
            self.set_adapter(task_name, trainable=trainable)

    def tensors_used_by(self, named, task_name: str | None):
        """The ``(name, tensor)`` pairs of ``named`` (e.g. ``model.state_dict().items()``) that the
        model computes with as :meth:`use` ``(task_name)``: every non-LoRA tensor and the task's own
        LoRA weights. peft's ``<layer>.base_layer.weight`` is reported as ``<layer>.weight``: with
        its adapters off a wrapper computes exactly its base layer, so the name must not matter."""
        key = self._keys.get(task_name)  # None (no adapter) for the backbone or a task without one
        for name, value in named:
            if not self._is_lora(name) or self._adapter_of(name) == key:
                yield name.replace(".base_layer.", "."), value

    @staticmethod
    def _is_lora(name: str) -> bool:
        return "lora_" in name

    @staticmethod
    def _adapter_of(name: str) -> str:
        # peft names LoRA tensors `...lora_A.<adapter>.weight`.
        return name.split(".")[-2]

    def adapter_parameters(self, task_name: str) -> dict[str, nn.Parameter]:
        """The LoRA parameters of ``task_name`` by full name."""
        if task_name not in self.adapters:
            raise KeyError(f"unknown adapter {task_name!r}; adapters: {self.adapters}")
        return {
            name: p
            for name, p in self.model.named_parameters()
            if self._is_lora(name) and self._adapter_of(name) == self._keys[task_name]
        }

    def adapter_state_dict(self, task_name: str) -> dict[str, Tensor]:
        """Detached copies of ``task_name``'s LoRA weights (for checkpoints)."""
        return {k: v.detach().clone() for k, v in self.adapter_parameters(task_name).items()}

    def num_parameters(self, task_name: str) -> int:
        """Parameters added by one adapter (the per-skill cost)."""
        return sum(p.numel() for p in self.adapter_parameters(task_name).values())
