"""Optical flow between consecutive camera frames."""

from __future__ import annotations

import cv2
import numpy as np
import torch

FLOW_BACKENDS = ("dis", "farneback", "raft")


def _to_gray(frame: np.ndarray) -> np.ndarray:
    # frame: uint8 [3, H, W] -> uint8 [H, W]
    return cv2.cvtColor(np.ascontiguousarray(frame.transpose(1, 2, 0)), cv2.COLOR_RGB2GRAY)


def compute_flow(prev: torch.Tensor, cur: torch.Tensor, backend: str = "dis") -> torch.Tensor:
    """Dense optical flow from ``prev`` to ``cur``.

    Args:
        prev: uint8 frames ``[..., 3, H, W]``.
        cur: uint8 frames of the same shape.
        backend: ``"dis"`` (OpenCV DIS, default) or ``"farneback"``.

    Returns:
        float32 flow ``[..., 2, H, W]`` (dx, dy in pixels).
    """
    if backend not in ("dis", "farneback"):
        raise ValueError(f"compute_flow: unknown backend {backend!r}; valid: ('dis', 'farneback')")
    if prev.shape != cur.shape or prev.shape[-3] != 3 or prev.dtype != torch.uint8:
        raise ValueError(
            f"compute_flow expects two uint8 tensors [..., 3, H, W] of one shape, "
            f"got {tuple(prev.shape)} {prev.dtype} and {tuple(cur.shape)} {cur.dtype}"
        )
    lead = prev.shape[:-3]
    h, w = prev.shape[-2:]
    p = prev.reshape(-1, 3, h, w).cpu().numpy()
    c = cur.reshape(-1, 3, h, w).cpu().numpy()
    out = np.empty((p.shape[0], 2, h, w), dtype=np.float32)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST) if backend == "dis" else None
    for i in range(p.shape[0]):
        g0, g1 = _to_gray(p[i]), _to_gray(c[i])
        if dis is not None:
            f = dis.calc(g0, g1, None)
        else:
            f = cv2.calcOpticalFlowFarneback(g0, g1, None, 0.5, 3, 9, 3, 5, 1.1, 0)
        out[i] = f.transpose(2, 0, 1)
    return torch.from_numpy(out).reshape(*lead, 2, h, w)
