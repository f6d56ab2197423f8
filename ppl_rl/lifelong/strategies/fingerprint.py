"""Fingerprints of the function a skill's policy computes: a sha256 over every tensor it reads.

Two equal fingerprints mean the evaluated function is the same to the last bit, so a seeded
evaluation of it gives the same result (:meth:`~ppl_rl.lifelong.strategies.Strategy.fingerprint`;
the stage loop then reuses the earlier evaluation). Each method says which tensors a skill's policy
reads: all of them (:func:`state_tensors`), the LoRA adapter of the skill only
(:meth:`~ppl_rl.modules.lora.TaskLoRA.tensors_used_by`), or the prompt components in scope
(:func:`pool_tensors_used`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Iterator

import torch
from torch import nn

Named = tuple[str, torch.Tensor]


def tensor_fingerprint(header: str, tensors: Iterable[Named]) -> str:
    """sha256 of ``header`` then every ``(name, tensor)``: the name and the tensor's bytes."""
    h = hashlib.sha256(header.encode())
    for name, value in tensors:
        h.update(name.encode())
        h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def state_tensors(modules: nn.Module) -> Iterator[Named]:
    """Every tensor of ``modules``' state dict (parameters and buffers), by name."""
    for name, value in modules.state_dict().items():
        if isinstance(value, torch.Tensor):
            yield name, value


def pool_tensors_used(tensors: Iterable[Named], uses_pool: bool, n_chunks: int) -> Iterator[Named]:
    """The tensors of ``tensors`` a prompt method's policy reads: the query network and prompt pool
    (``query.*``, ``pool.*``) only where the pool takes part (``uses_pool``), and of the pool only
    its first ``n_chunks`` chunks (the components in the skill's scope); every other tensor."""
    for name, value in tensors:
        if name.startswith(("pool.", "query.")):
            if not uses_pool or name.endswith("_extra_state"):
                continue
            if name.startswith("pool.") and int(name.rsplit(".", 1)[-1]) >= n_chunks:
                continue
        yield name, value
