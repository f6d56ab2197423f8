"""Run folders: configuration guard, atomic checkpoints and a resumable progress journal.

A run folder holds::

    <run>/config.json          the configuration the run was created with
    <run>/state.json           the progress journal (which pipeline steps are done, with payloads)
    <run>/checkpoints/<name>.pt          checkpoints (torch.save)
    <run>/checkpoints/<name>.pt.sha256   their digests

The folder's location is not part of its configuration: a run folder moved or copied elsewhere
resumes there (:data:`LOCATION_KEYS` are left out of the comparison; nothing inside the folder
refers to where it is).

Every file is written atomically (:mod:`ppl_rl.fileio`: temporary file in the same folder, ``fsync``,
``os.replace``), so a crash leaves either the previous file or the new one, never a torn one. A
checkpoint's digest is checked on load, so a truncated or corrupted file is detected and named in
the error.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from ppl_rl.config import ConfigError

# The writers are re-exported: they lived here before ppl_rl.fileio, and code outside this
# package's run-folder layer (docs/learning/plot.py) still imports them from this module.
from ppl_rl.fileio import _fsync_dir, atomic_write_bytes, atomic_write_json, atomic_write_text, sha256_file

__all__ = [
    "LOCATION_KEYS",
    "CheckpointError",
    "ConfigMismatchError",
    "RunDir",
    "RunFolderError",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "config_diff",
]

CONFIG_FILE = "config.json"
STATE_FILE = "state.json"
CHECKPOINT_DIR = "checkpoints"
_DIGEST_SUFFIX = ".sha256"


#: Settings that say where the run folder is, not how the run computes: never a difference
#: between the configuration a folder was made with and the one it is resumed with.
LOCATION_KEYS = ("run_dir",)


class ConfigMismatchError(ConfigError):
    """An existing run folder was opened with a different configuration.

    A :class:`~ppl_rl.config.ConfigError` (so a ``ValueError``): its one-line message lists every
    difference, and the recipes report it as ``error: <message>`` with exit status 2.
    """


class RunFolderError(RuntimeError):
    """A file of a run folder (journal, checkpoint) is missing, truncated or corrupted; the message
    is one line naming it. The recipes report it as ``error: <message>`` with exit status 2."""


class CheckpointError(RunFolderError):
    """A checkpoint is missing, truncated or corrupted."""


def flatten_config(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict to one level, keys joined with dots (``{"a": {"b": 1}}`` -> ``{"a.b": 1}``)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping) and v:
            out.update(flatten_config(v, key))
        else:
            out[key] = v
    return out


_MISSING = "<missing>"


def config_diff(old: Mapping[str, Any], new: Mapping[str, Any], added: Mapping[str, Any] | None = None,
                ignore: tuple[str, ...] = ()) -> list[str]:
    """Lists the differences between two (nested) configurations as ``"key: old -> new"`` lines.

    Keys of nested dicts are joined with dots; a key present on one side only shows ``<missing>``
    on the other. Both sides are compared after a JSON round trip, so tuples equal lists.

    Args:
        old: the configuration a run was made with.
        new: the configuration it is opened with.
        added: settings added to the package after ``old`` could have been made, each with the
            value that computes what the code before it computed (``{"eval.workers": 1}``). A key
            missing from ``old`` is no difference when ``new`` has it at that value, or at ``None``
            (the neutral default of an added setting).
        ignore: flattened keys never listed (e.g. :data:`LOCATION_KEYS`).
    """
    a = flatten_config(json.loads(json.dumps(old, default=str)))
    b = flatten_config(json.loads(json.dumps(new, default=str)))
    added = json.loads(json.dumps(dict(added or {}), default=str))
    lines = []
    for key in sorted(set(a) | set(b)):
        if key in ignore:
            continue
        va, vb = a.get(key, _MISSING), b.get(key, _MISSING)
        if va == _MISSING and (vb is None or (key in added and added[key] == vb)):
            continue
        if va != vb:
            lines.append(f"{key}: {va!r} -> {vb!r}")
    return lines


def _read_digests(sidecar: Path) -> list[str]:
    # The first line is the latest digest; a second one is accepted only during a save (see
    # RunDir.save_checkpoint) so that the previous checkpoint stays valid until it is replaced.
    if not sidecar.exists():
        return []
    return [line.strip() for line in sidecar.read_text().splitlines() if line.strip()]


class RunDir:
    """A run folder with a configuration guard, atomic checkpoints and a progress journal.

    Args:
        path: the run folder.
        config: the run's configuration (JSON-serialisable dict).
        resume: when the folder already holds a run with the same configuration, continue it
            (default). With ``resume=False`` an existing run raises ``FileExistsError`` unless
            ``overwrite=True``.
        overwrite: delete an existing run folder and start afresh. Never implied.
        added_settings: settings added to the package after older runs were made, with the value
            that computes what the earlier code did (:func:`config_diff`): such a run resumes
            when its configuration lacks them and the new one has that value.

    The folder's own location (:data:`LOCATION_KEYS`, e.g. ``run_dir``) is not compared: a folder
    moved or copied elsewhere resumes there. ``config.json`` keeps the configuration as created.

    Raises:
        ConfigMismatchError: the folder holds a run created with another configuration; the
            one-line message lists every difference as ``key: old -> new``.
        FileExistsError: the folder holds a run and neither ``resume`` nor ``overwrite`` is set.

    Example:
        >>> import tempfile
        >>> run = RunDir(tempfile.mkdtemp() + "/run", {"lr": 1e-3})
        >>> run.mark_done("demos", {"n": 10})
        >>> run.is_done("demos"), run.payload("demos")
        (True, {'n': 10})
    """

    def __init__(
        self,
        path: str | os.PathLike,
        config: Mapping[str, Any],
        resume: bool = True,
        overwrite: bool = False,
        added_settings: Mapping[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        self.config = json.loads(json.dumps(dict(config), default=str))
        cfg_file = self.path / CONFIG_FILE
        if cfg_file.exists():
            if overwrite:
                shutil.rmtree(self.path)
            elif not resume:
                raise FileExistsError(
                    f"Run folder {self.path} already holds a run; pass resume=True to continue it "
                    "or overwrite=True to delete it."
                )
            else:
                try:
                    old = json.loads(cfg_file.read_text())
                except (OSError, json.JSONDecodeError) as e:
                    raise RunFolderError(f"{cfg_file} is unreadable ({e}); the run folder is damaged") from None
                # A setting added to the package after the run was made, at ``None`` or at the
                # value that reproduces the code that made the run, is not a difference.
                diff = config_diff(old, self.config, added=added_settings, ignore=LOCATION_KEYS)
                if diff:
                    raise ConfigMismatchError(
                        f"run folder {self.path} was created with a different configuration "
                        f"(key: old -> new): {'; '.join(diff)}; use another run_dir, or overwrite=true "
                        f"to start afresh")
        self.path.mkdir(parents=True, exist_ok=True)
        if not cfg_file.exists():
            atomic_write_json(cfg_file, self.config)
        self._state = self._read_state()

    # --- journal -------------------------------------------------------------------------------
    @property
    def state_file(self) -> Path:
        return self.path / STATE_FILE

    def _read_state(self) -> dict[str, Any]:
        if not self.state_file.exists():
            return {"done": {}}
        try:
            state = json.loads(self.state_file.read_text())
        except json.JSONDecodeError as e:
            raise RunFolderError(f"Progress journal {self.state_file} is not valid JSON: {e}") from e
        if not isinstance(state, dict) or not isinstance(state.get("done"), dict):
            # A damaged file, not a caller's type mistake: same error as the JSON failure above.
            raise RunFolderError(f"Progress journal {self.state_file} lacks a 'done' mapping.")  # noqa: TRY004
        return state

    def is_done(self, step: str) -> bool:
        """Whether the pipeline step ``step`` (e.g. ``"pretrain"``, ``"stage/1/eval"``) is done."""
        return step in self._state["done"]

    def mark_done(self, step: str, payload: Any = None) -> None:
        """Records ``step`` as done with a JSON-serialisable ``payload``; written atomically."""
        json.dumps(payload, allow_nan=False)  # fail before touching the journal
        self._state["done"][step] = {"payload": payload}
        atomic_write_json(self.state_file, self._state)

    def journaled(self, step: str, compute: Callable[[], Any]) -> Any:
        """The payload of ``step``: read back when it is done, else computed by ``compute()`` and recorded.

        Example:
            >>> import tempfile
            >>> run = RunDir(tempfile.mkdtemp() + "/run", {})
            >>> run.journaled("eval", lambda: {"success": 0.5}), run.journaled("eval", lambda: 1 / 0)
            ({'success': 0.5}, {'success': 0.5})
        """
        if self.is_done(step):
            return self.payload(step)
        payload = compute()
        self.mark_done(step, payload)
        return payload

    def payload(self, step: str) -> Any:
        """The payload recorded with ``step``.

        Raises:
            KeyError: the step is not done; the message lists the steps that are.
        """
        if step not in self._state["done"]:
            raise KeyError(f"Step '{step}' is not done; done steps: {sorted(self._state['done'])}.")
        return self._state["done"][step]["payload"]

    def done_steps(self) -> list[str]:
        """Steps done so far, in the order they were marked."""
        return list(self._state["done"])

    # --- checkpoints ---------------------------------------------------------------------------
    def checkpoint_path(self, name: str) -> Path:
        """Path of checkpoint ``name`` (``.pt`` appended when missing)."""
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"Invalid checkpoint name {name!r}: use a plain file name.")
        if not name.endswith(".pt"):
            name = name + ".pt"
        return self.path / CHECKPOINT_DIR / name

    def save_checkpoint(self, name: str, obj: Any) -> Path:
        """Saves ``obj`` with ``torch.save`` atomically, with a sha256 digest sidecar.

        Order of operations, so that a crash at any point leaves a loadable checkpoint (the
        previous one or the new one) and never deletes the previous good one early:

        1. ``torch.save`` to a temporary file in the same folder, ``fsync``, hash it;
        2. atomically write the sidecar listing both the new digest and the previous one;
        3. ``os.replace`` the temporary file onto the checkpoint;
        4. atomically rewrite the sidecar with the new digest only.

        Returns:
            The checkpoint's path.
        """
        path = self.checkpoint_path(name)
        sidecar = Path(str(path) + _DIGEST_SUFFIX)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(obj, f)
                f.flush()
                os.fsync(f.fileno())
            digest = sha256_file(Path(tmp))
            # Keep accepting the file now in place, if it is a good one (hashing it, not trusting the
            # sidecar's first line, which may name a save that crashed before its rename).
            previous = []
            if path.exists():
                current = sha256_file(path)
                if current in _read_digests(sidecar):
                    previous = [current]
            atomic_write_text(sidecar, "\n".join([digest, *previous]) + "\n")
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        _fsync_dir(path.parent)
        atomic_write_text(sidecar, digest + "\n")
        return path

    def has_checkpoint(self, name: str) -> bool:
        """Whether checkpoint ``name`` exists (with its digest)."""
        path = self.checkpoint_path(name)
        return path.exists() and Path(str(path) + _DIGEST_SUFFIX).exists()

    def load_checkpoint(self, name: str, map_location: Any = "cpu", weights_only: bool = False) -> Any:
        """Loads checkpoint ``name`` after checking its sha256 digest.

        Args:
            name: checkpoint name.
            map_location: passed to ``torch.load``.
            weights_only: passed to ``torch.load`` (``False`` by default: checkpoints hold
                normalisation stats and configs next to tensors, all written by this package).

        Raises:
            CheckpointError: missing file or digest, or a digest mismatch (truncated or corrupted
                file); the message names the file.
        """
        path = self.checkpoint_path(name)
        sidecar = Path(str(path) + _DIGEST_SUFFIX)
        if not path.exists():
            raise CheckpointError(f"Checkpoint {path} does not exist.")
        if not sidecar.exists():
            raise CheckpointError(
                f"Checkpoint {path} has no digest file {sidecar.name}; it may be incomplete."
            )
        accepted = _read_digests(sidecar)
        actual = sha256_file(path)
        if actual not in accepted:
            raise CheckpointError(
                f"Checkpoint {path} is corrupted or truncated: sha256 {actual[:12]}... does not "
                f"match the recorded {accepted[0][:12] if accepted else '<none>'}... "
                f"({path.stat().st_size} bytes)."
            )
        return torch.load(path, map_location=map_location, weights_only=weights_only)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r}, done={self.done_steps()})"


def default_run_dir(cfg: Any) -> Path:
    """``runs/<method>_<profile>_seed<seed>``: the run folder when ``run_dir`` is not set."""
    return Path("runs") / f"{cfg.method}_{cfg.profile}_seed{cfg.seed}"
