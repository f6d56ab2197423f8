"""Primitive Prompt Learning (PPL) for lifelong robot manipulation, as TorchRL modules."""

from __future__ import annotations

__version__ = "0.1.0"
