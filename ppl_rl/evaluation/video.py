"""Writing evaluation episodes as videos (mp4 through OpenCV, gif through Pillow)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

__all__ = ["write_video"]


def _to_hwc_uint8(frames: torch.Tensor | np.ndarray) -> np.ndarray:
    arr = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    if arr.ndim != 4 or arr.shape[1] not in (1, 3):
        raise ValueError(f"Expected frames of shape [T, C, H, W] with C in (1, 3); got {arr.shape}.")
    if arr.dtype != np.uint8:
        raise ValueError(f"Expected uint8 frames; got {arr.dtype}.")
    arr = np.transpose(arr, (0, 2, 3, 1))
    if arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    return np.ascontiguousarray(arr)


def write_video(frames: torch.Tensor | np.ndarray, path: str | os.PathLike, fps: int = 20) -> Path:
    """Writes ``frames`` (uint8 ``[T, C, H, W]``, RGB) to ``path``.

    The format follows the suffix: ``.mp4`` through ``cv2.VideoWriter`` (``mp4v`` codec, available
    in the headless wheel), ``.gif`` through Pillow. The file is written under a temporary name and
    renamed, so an interrupted write never leaves a half video under the final name.

    Args:
        frames: the frames, channels first.
        path: destination (``.mp4`` or ``.gif``).
        fps: frames per second.

    Returns:
        The path written.

    Raises:
        ValueError: bad frame shape/dtype, empty input, or unsupported suffix.
        RuntimeError: OpenCV could not open a writer.
    """
    path = Path(path)
    arr = _to_hwc_uint8(frames)
    if len(arr) == 0:
        raise ValueError("No frames to write.")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    suffix = path.suffix.lower()
    if suffix == ".mp4":
        import cv2

        h, w = arr.shape[1:3]
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not writer.isOpened():
            raise RuntimeError(f"cv2.VideoWriter could not open {tmp} (mp4v codec).")
        try:
            for frame in arr:
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
    elif suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in arr]
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    else:
        raise ValueError(f"Unsupported video suffix {path.suffix!r}; use '.mp4' or '.gif'.")
    os.replace(tmp, path)
    return path
