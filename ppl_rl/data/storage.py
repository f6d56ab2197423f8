"""On-disk demonstration storage: one memory-mapped TensorDict per skill plus ``meta.json``.

Layout of a skill folder (``<root>/<suite>/<skill>/``)::

    meta.json          written last and atomically; its absence marks an incomplete folder
    storage/           ``TensorDict.memmap`` of every stored step (tensordict's own layout:
                       one ``.memmap`` file per key, nested keys as sub-folders)

Rows of the storage are control steps, episodes back to back, with the keys
``EPISODE`` (int64), ``STEP`` (int64), ``STATE`` (float32 ``[S]``), ``IMAGE`` (uint8
``[3, H, W]``), ``FLOW`` (float16 ``[2, H, W]``, cast to float32 when sampled), ``ACTION``
(float32 ``[A]``) and ``SKILL_ID`` (int64). ``IMAGE`` and ``FLOW`` are absent together from a
*state-only* folder (e.g. one imported from robomimic's low-dim files), which only policies that
read neither can train on. The instruction is in ``meta.json`` only (a string per step would be
wasted space). Other files a writer puts beside ``storage/`` (:meth:`DemoWriter.side_file`, e.g.
what an HDF5 import keeps of its source) travel with the folder. Episodes are stored unpadded, so the same folder serves any
``n_obs_steps``/``horizon``; window padding is index arithmetic in :mod:`ppl_rl.data.dataset`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage

import ppl_rl
from ppl_rl.fileio import atomic_write_json, sha256_file
from ppl_rl.keys import ACTION, EPISODE, EXPERT_ACTION, FLOW, IMAGE, SKILL_ID, STATE, STEP

#: Identifies a demo folder written by this module.
FORMAT_NAME = "ppl_rl.demos"
#: Bumped whenever the stored layout changes in a way older readers cannot read.
FORMAT_VERSION = 1
META_FILE = "meta.json"
STORAGE_DIR = "storage"
#: Keys every stored step carries.
STEP_KEYS = (EPISODE, STEP, STATE, ACTION, SKILL_ID)
#: Keys an episode handed to :class:`DemoWriter` must carry (EPISODE and STEP are assigned).
EPISODE_KEYS = (STATE, ACTION)
#: The camera and its optical flow: stored for every episode of a folder, or (a state-only
#: folder) for none.
VISUAL_KEYS = (IMAGE, FLOW)
#: Keys stored when the episodes carry them (all episodes of a folder, or none).
OPTIONAL_KEYS = (EXPERT_ACTION,)
_FLOW_DTYPE = torch.float16


class DemoDatasetError(RuntimeError):
    """A demo folder is missing, incomplete, corrupted or of an incompatible format."""


def skill_dir(root: str | os.PathLike, suite: str, skill: str) -> Path:
    """Folder holding the demos of ``skill`` of ``suite`` under ``root``."""
    return Path(root) / suite / skill


def check_target(path: str | os.PathLike, overwrite: bool) -> None:
    """Refuse to collect into a non-empty folder unless ``overwrite`` is set.

    Raises:
        FileExistsError: ``path`` exists and is not empty, and ``overwrite`` is False.
    """
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())) and not overwrite:
        raise FileExistsError(
            f"demo folder {str(path)!r} is not empty; pass overwrite=True to replace it "
            f"(the old folder is kept until the new one is complete)"
        )


@contextlib.contextmanager
def _quiet_torchrl() -> Iterator[None]:
    # LazyMemmapStorage logs its initialisation at INFO on TorchRL's own (coloured, stdout)
    # handler; a recipe's output is its result line, not TorchRL's bookkeeping.
    torchrl_log = logging.getLogger("torchrl")
    level = torchrl_log.level
    torchrl_log.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        torchrl_log.setLevel(level)


def has_images(data: TensorDictBase) -> bool:
    """Whether a folder's storage holds images and flow (``False``: a state-only folder)."""
    return IMAGE in data.keys(True, True)


def _array_files(storage: Path) -> list[Path]:
    # Only the arrays are checksummed: tensordict's own json files carry no data and their
    # content is tensordict's business (it may add fields between versions).
    return sorted(p for p in storage.rglob("*.memmap") if p.is_file())


def file_checksums(storage: str | os.PathLike) -> tuple[dict[str, dict[str, Any]], str]:
    """Size and sha256 of every array file under ``storage``, plus an overall checksum.

    Returns:
        ``({relative_path: {"bytes": int, "sha256": str}}, overall_sha256)``; the overall checksum
        hashes the sorted ``relative_path:sha256`` lines, so two folders with bit-identical
        arrays have the same checksum.
    """
    storage = Path(storage)
    files = {}
    for p in _array_files(storage):
        rel = p.relative_to(storage).as_posix()
        files[rel] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
    overall = hashlib.sha256("".join(f"{k}:{v['sha256']}\n" for k, v in sorted(files.items())).encode())
    return files, overall.hexdigest()


class DemoWriter:
    """Writes the episodes of one skill into a demo folder, atomically.

    Episodes stream into a scratch TorchRL :class:`~torchrl.data.LazyMemmapStorage` (sparse
    files sized for ``capacity`` steps) inside a temporary sibling folder; :meth:`finalize`
    compacts them into a tight ``TensorDict.memmap``, checksums the arrays, writes ``meta.json``
    last (tmp file + ``os.replace``) and only then swaps the folder into place. A crash at any
    point leaves the target folder untouched (or, with ``overwrite``, the old folder intact), and
    :meth:`abort` (or leaving the ``with`` block on an error) also removes the parent folders the
    writer created, so that a failed write leaves nothing behind.

    Args:
        path: target skill folder.
        capacity: upper bound on the number of stored steps (e.g. episodes * horizon).
        overwrite: replace a non-empty ``path``. Defaults to False (refuse).

    Example:
        >>> import torch, tempfile
        >>> from tensordict import TensorDict
        >>> from ppl_rl.keys import ACTION, FLOW, IMAGE, STATE
        >>> ep = TensorDict({STATE: torch.zeros(5, 3), IMAGE: torch.zeros(5, 3, 8, 8, dtype=torch.uint8),
        ...                  FLOW: torch.zeros(5, 2, 8, 8), ACTION: torch.zeros(5, 4)}, [5])
        >>> with DemoWriter(tempfile.mkdtemp() + "/s", capacity=10) as w:
        ...     w.add_episode(ep)
        ...     meta = w.finalize({"skill": "s"})
        >>> meta["n_steps"]
        5
    """

    def __init__(self, path: str | os.PathLike, capacity: int, overwrite: bool = False):
        if capacity <= 0:
            raise ValueError(f"DemoWriter: capacity must be positive, got {capacity}")
        self.path = Path(path)
        check_target(self.path, overwrite)
        self.overwrite = overwrite
        self.capacity = int(capacity)
        # The folders this writer creates above the target, deepest first: removed again on abort.
        self._created = [p for p in [self.path.parent, *self.path.parent.parents] if not p.exists()]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.parent / f".{self.path.name}.tmp-{os.getpid()}"
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        self._tmp.mkdir()
        self._scratch = LazyMemmapStorage(self.capacity, scratch_dir=str(self._tmp / "scratch"))
        self._n_steps = 0
        self._lengths: list[int] = []
        self._optional: tuple | None = None  # the optional keys, fixed by the first episode
        self._visual: bool | None = None  # images and flow, fixed by the first episode
        self._done = False

    @property
    def n_episodes(self) -> int:
        return len(self._lengths)

    @property
    def n_steps(self) -> int:
        return self._n_steps

    def side_file(self, name: str) -> Path:
        """Where to write a file that lives beside ``storage/`` in the finished folder.

        The path is inside the writer's temporary folder, so the file appears with the folder
        (atomically) or not at all. It is not part of the arrays' checksum: its writer records
        what verifies it in the meta.
        """
        if self._done:
            raise RuntimeError("DemoWriter: side_file after finalize/abort")
        if not name or "/" in name or name.startswith(".") or name in (META_FILE, STORAGE_DIR, "scratch"):
            raise ValueError(f"DemoWriter: {name!r} is not a valid side file name")
        return self._tmp / name

    def add_episode(self, episode: TensorDictBase, skill_id: int | None = None) -> None:
        """Append one episode (a TensorDict of batch ``[T]``).

        Args:
            episode: holds ``STATE`` float ``[T, S]``, ``ACTION`` float ``[T, A]``, ``IMAGE``
                uint8 ``[T, 3, H, W]`` with ``FLOW`` float ``[T, 2, H, W]`` (both, or neither in
                every episode: a state-only folder) and optionally ``SKILL_ID`` (``[T]`` or
                ``[T, 1]``) and ``EXPERT_ACTION``. Other keys are ignored.
            skill_id: used when ``episode`` has no ``SKILL_ID``.
        """
        if self._done:
            raise RuntimeError("DemoWriter: add_episode after finalize/abort")
        if episode.batch_dims != 1 or episode.batch_size[0] == 0:
            raise ValueError(f"DemoWriter: an episode must be a TensorDict of batch [T>0], got {episode.batch_size}")
        t = episode.batch_size[0]
        missing = [k for k in EPISODE_KEYS if k not in episode.keys(True, True)]
        if missing:
            raise ValueError(f"DemoWriter: episode lacks keys {missing}; required: {list(EPISODE_KEYS)}")
        present = [k for k in VISUAL_KEYS if k in episode.keys(True, True)]
        if len(present) == 1:
            raise ValueError(f"DemoWriter: episode carries {present[0]!r} alone; {list(VISUAL_KEYS)} are stored "
                             f"together or not at all")
        visual = bool(present)
        if self._visual is None:
            self._visual = visual
        elif visual != self._visual:
            raise ValueError(f"DemoWriter: episode {self.n_episodes} {'carries' if visual else 'lacks'} images, "
                             f"the earlier ones {'do not' if visual else 'do'}; a folder stores them for all or none")
        if visual:
            img = episode.get(IMAGE)
            flow = episode.get(FLOW)
            if img.dtype != torch.uint8 or img.ndim != 4 or img.shape[1] != 3:
                raise ValueError(f"DemoWriter: {IMAGE} must be uint8 [T, 3, H, W], got {img.dtype} "
                                 f"{tuple(img.shape)}")
            if flow.ndim != 4 or flow.shape[1] != 2 or flow.shape[2:] != img.shape[2:]:
                raise ValueError(f"DemoWriter: {FLOW} must be [T, 2, H, W] matching the image, "
                                 f"got {tuple(flow.shape)}")
        if SKILL_ID in episode:
            sid = episode.get(SKILL_ID).reshape(t).to(torch.int64)
        elif skill_id is not None:
            sid = torch.full((t,), int(skill_id), dtype=torch.int64)
        else:
            raise ValueError(f"DemoWriter: episode lacks {SKILL_ID!r} and no skill_id was given")
        if self._n_steps + t > self.capacity:
            raise ValueError(
                f"DemoWriter: capacity {self.capacity} exceeded ({self._n_steps} stored + {t} new steps)"
            )
        optional = tuple(k for k in OPTIONAL_KEYS if k in episode.keys(True, True))
        if self._optional is None:
            self._optional = optional
        elif optional != self._optional:
            raise ValueError(f"DemoWriter: episode {self.n_episodes} carries optional keys {list(optional)}, "
                             f"the earlier ones {list(self._optional)}; a folder stores them for all or none")
        for key in optional:
            if episode.get(key).shape != episode.get(ACTION).shape:
                raise ValueError(f"DemoWriter: {key!r} must be shaped like {ACTION!r} "
                                 f"{tuple(episode.get(ACTION).shape)}, got {tuple(episode.get(key).shape)}")
        row = TensorDict(
            {
                EPISODE: torch.full((t,), self.n_episodes, dtype=torch.int64),
                STEP: torch.arange(t, dtype=torch.int64),
                STATE: episode.get(STATE).to(torch.float32),
                **({IMAGE: img, FLOW: flow.to(_FLOW_DTYPE)} if visual else {}),
                ACTION: episode.get(ACTION).to(torch.float32),
                SKILL_ID: sid,
                **{k: episode.get(k).to(torch.float32) for k in optional},
            },
            batch_size=[t],
        )
        with _quiet_torchrl():
            self._scratch.set(torch.arange(self._n_steps, self._n_steps + t), row)
        self._n_steps += t
        self._lengths.append(t)

    def finalize(self, meta: dict[str, Any]) -> dict[str, Any]:
        """Compact, checksum, write ``meta.json`` and move the folder into place.

        Args:
            meta: descriptive fields (skill, instruction, suite, env settings, ...); the writer
                adds format, version, counts, episode lengths, file list and checksum.

        Returns:
            The full meta dictionary written to ``meta.json``.
        """
        if self._done:
            raise RuntimeError("DemoWriter: finalize called twice")
        if self.n_episodes == 0:
            raise ValueError(f"DemoWriter: no episode to store in {str(self.path)!r}")
        storage = self._tmp / STORAGE_DIR
        data = self._scratch[: self._n_steps]
        data.memmap(prefix=str(storage), copy_existing=True, num_threads=0)
        del data
        self._scratch = None
        shutil.rmtree(self._tmp / "scratch")
        files, checksum = file_checksums(storage)
        full = dict(meta)
        full.update(
            format=FORMAT_NAME,
            format_version=FORMAT_VERSION,
            ppl_rl_version=ppl_rl.__version__,
            n_episodes=self.n_episodes,
            n_steps=self._n_steps,
            episode_lengths=list(self._lengths),
            storage=STORAGE_DIR,
            files=files,
            checksum=checksum,
        )
        atomic_write_json(self._tmp / META_FILE, full)
        self._swap()
        self._done = True
        return full

    def _swap(self) -> None:
        old = None
        if self.path.exists():
            old = self.path.parent / f".{self.path.name}.old-{os.getpid()}"
            if old.exists():
                shutil.rmtree(old)
            os.replace(self.path, old)
        os.replace(self._tmp, self.path)
        if old is not None:
            shutil.rmtree(old)

    def abort(self) -> None:
        """Drop everything written so far; the target folder is left as it was."""
        self._scratch = None
        if self._tmp.exists():
            shutil.rmtree(self._tmp, ignore_errors=True)
        for folder in self._created:  # deepest first; only while empty (another writer may use it)
            try:
                folder.rmdir()
            except OSError:
                break
        self._done = True

    def __enter__(self) -> DemoWriter:  # noqa: PYI034
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._done:
            self.abort()


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check ``meta.json`` of a skill folder (no array is opened).

    Raises:
        DemoDatasetError: folder missing, ``meta.json`` missing or unreadable, or written in an
            incompatible format version.
    """
    path = Path(path)
    if not path.is_dir():
        raise DemoDatasetError(
            f"no demo folder at {str(path)!r}; collect demos first (python recipes/collect_demos.py)"
        )
    meta_path = path / META_FILE
    if not meta_path.is_file():
        raise DemoDatasetError(
            f"{str(meta_path)!r} is missing: the folder is incomplete (collection did not finish); "
            f"collect again with overwrite=True"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DemoDatasetError(f"{str(meta_path)!r} is unreadable: {e}") from e
    if meta.get("format") != FORMAT_NAME:
        raise DemoDatasetError(f"{str(meta_path)!r}: not a {FORMAT_NAME} folder (format={meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DemoDatasetError(
            f"{str(meta_path)!r}: data-format version {meta.get('format_version')!r} is incompatible with "
            f"this ppl_rl (reads version {FORMAT_VERSION}); collect the demos again"
        )
    for field in ("n_steps", "n_episodes", "files", "checksum", "storage"):
        if field not in meta:
            raise DemoDatasetError(f"{str(meta_path)!r}: field {field!r} missing")
    return meta


def open_demo_folder(path: str | os.PathLike, verify: bool = True) -> tuple[TensorDict, dict[str, Any]]:
    """Validate a skill folder and open its storage memory-mapped.

    Args:
        path: the skill folder.
        verify: also check every array's sha256 against ``meta.json`` (reads all bytes once;
            about a second per GB). Sizes are always checked.

    Returns:
        ``(data, meta)``: the memory-mapped TensorDict of batch ``[n_steps]`` and the meta dict.

    Raises:
        DemoDatasetError: naming the file and what is wrong with it.
    """
    path = Path(path)
    meta = read_meta(path)
    storage = path / meta["storage"]
    for rel, info in sorted(meta["files"].items()):
        f = storage / rel
        if not f.is_file():
            raise DemoDatasetError(f"{str(f)!r} is missing (listed in {str(path / META_FILE)!r})")
        size = f.stat().st_size
        if size != info["bytes"]:
            raise DemoDatasetError(
                f"{str(f)!r} is truncated or altered: {size} bytes, expected {info['bytes']}"
            )
        if verify and sha256_file(f) != info["sha256"]:
            raise DemoDatasetError(f"{str(f)!r}: checksum mismatch (sha256 differs from {META_FILE})")
    try:
        data = TensorDict.load_memmap(str(storage))
    except Exception as e:  # tensordict raises assorted errors on damaged json files
        raise DemoDatasetError(f"{str(storage)!r}: cannot open the memmap storage: {e}") from e
    missing = [k for k in STEP_KEYS if k not in data.keys(True, True)]
    visual = [k for k in VISUAL_KEYS if k in data.keys(True, True)]
    if len(visual) == 1:
        missing.append([k for k in VISUAL_KEYS if k not in visual][0])
    if missing:
        raise DemoDatasetError(f"{str(storage)!r}: keys {missing} missing from the storage")
    if data.batch_size != torch.Size([meta["n_steps"]]):
        raise DemoDatasetError(
            f"{str(storage)!r}: holds {tuple(data.batch_size)} steps, {META_FILE} says {meta['n_steps']}"
        )
    return data, meta
