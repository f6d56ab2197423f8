"""Import and export of robomimic-format HDF5 demonstrations (robomimic, MimicGen, LIBERO).

The layout, as robomimic documents it (``docs/datasets/overview.md``, "Dataset Structure") and as
LIBERO writes it (``scripts/create_dataset.py``)::

    data/                    group; attrs ``total`` (steps in the file), ``env_args`` (a JSON string:
                             ``env_name``, ``type``, ``env_kwargs``); LIBERO adds ``problem_info``
                             (JSON holding ``language_instruction``), ``env_name``, ``num_demos``, ...
      demo_<i>/              one group per trajectory; attrs ``num_samples`` (its length T),
                             ``model_file`` (the MJCF), LIBERO's ``init_state``
        actions              [T, A]
        obs/<key>            [T, ...]: low-dimensional keys [T, d] (robomimic: ``robot0_eef_pos``,
                             ``robot0_gripper_qpos``, ``object``; LIBERO: ``ee_pos``, ``ee_ori``,
                             ``gripper_states``, ``joint_states``), images [T, H, W, 3] uint8
                             (``agentview_image``; LIBERO: ``agentview_rgb``, ``eye_in_hand_rgb``)
        next_obs/<key>       robomimic only (LIBERO's files have none)
        rewards, dones       [T]
        states               [T, D] flattened simulator states (what env_args replay restores)
        datagen_info/...     MimicGen only (source poses, subtask signals)
    mask/<filter_key>        demo names as byte strings (``np.array(names, dtype="S")``, as robomimic's
                             ``file_utils.create_hdf5_filter_key`` writes them), e.g. ``mask/train``,
                             ``mask/valid``

Demos are read in robomimic's order, by the integer after ``demo_`` (``SequenceDataset.
load_demo_info`` in ``robomimic/utils/dataset.py``), all of them or those a filter key names.

:func:`import_hdf5` writes one ppl_rl demo folder (:class:`~ppl_rl.data.storage.DemoWriter`): the
state is the chosen obs keys concatenated in the given order (float32), the image is the chosen
image key channels-first, resized when asked, and the flow is computed from those images by
:func:`~ppl_rl.data.collect.flow_of_episode`, as collection computes it. Without an image key the
folder is *state-only* (robomimic's ``low_dim.hdf5`` files have no camera): no image, no flow, for
policies that read the state only; a prompt query that reads the flow then has no source in the
folder (the text-only query, ``method=ppl_text``, needs none). Images are taken as stored: LIBERO's
are rendered upside down (``data.attrs["macros_image_convention"] == "opengl"``) and stay so.

Nothing of the source is lost: what the folder does not hold exactly (simulator ``states``,
rewards, dones, masks, ``model_file``, ``init_state``, the other obs keys, ``next_obs``, MimicGen's
``datagen_info``, every attribute, and the used datasets whose dtype float32 cannot hold) is kept
beside the storage in ``source.hdf5`` (:data:`KEPT_FILE`, of the imported demos only; its size and
sha256 are in ``meta.json``), unless ``keep_source=False``.

:func:`export_hdf5` writes any demo folder in that layout. From a folder that kept its source (or
given the source file), the file holds every dataset and attribute of the source, dtypes included,
bit for bit (restricted to the folder's demos for a filtered import). Beside them it writes, under
names robomimic and LIBERO readers never ask for: ``data.attrs["ppl_rl"]`` (JSON: the folder's
meta and the obs layout; exports of older versions carried it in ``env_args["ppl_rl"]``, still
read), ``demo_<i>/ppl_skill_id``, ``demo_<i>/ppl_expert_actions`` (when the folder stores the
expert's clean actions) and ``demo_<i>/obs/ppl_flow`` (float16 ``[T, 2, H, W]``, only for a demo
whose stored flow is not what recomputing it from the images gives bit for bit; recomputation is
deterministic on one machine). The policy's state is written under its own obs keys (those it was
imported from, else ``obs/state``), never under ``states``, which is the simulator's. Importing an
export therefore gives back the same arrays, bit for bit (the same checksum), and the same meta.
A folder with no source (collected) gets no ``next_obs`` and no ``states`` (robomimic reads such a
file with ``hdf5_load_next_obs=False``).

Bad input (a truncated or damaged file, a damaged chunk, a missing key, NaN or Inf in the actions
or the state) is refused with one :class:`HDF5DataError` line naming the file and the path inside
it, and leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import copy
import datetime
import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from ppl_rl.data.collect import flow_of_episode
from ppl_rl.data.storage import (
    FORMAT_NAME,
    FORMAT_VERSION,
    DemoDatasetError,
    DemoWriter,
    check_target,
    has_images,
    open_demo_folder,
    skill_dir,
)
from ppl_rl.errors import ConfigError
from ppl_rl.fileio import sha256_file
from ppl_rl.keys import ACTION, EXPERT_ACTION, FLOW, IMAGE, SKILL_ID, STATE

__all__ = ["KEPT_FILE", "HDF5DataError", "export_hdf5", "import_hdf5"]

#: Attribute of ``data`` (and, in older exports, key of ``env_args``) that carries a ppl_rl
#: folder's meta and obs layout.
PPL_RECORD_KEY = "ppl_rl"
#: Obs key of the stored flow (only where recomputing it would not give it back).
FLOW_OBS_KEY = "ppl_flow"
#: Demo datasets of the per-step skill index and of the expert's clean actions.
SKILL_ID_KEY = "ppl_skill_id"
EXPERT_ACTION_KEY = "ppl_expert_actions"
#: What an import keeps of its source file, beside the folder's ``storage/``.
KEPT_FILE = "source.hdf5"
#: Names used by :func:`export_hdf5` for a folder that was not imported from HDF5.
DEFAULT_IMAGE_KEY = "agentview_rgb"
DEFAULT_STATE_KEY = "state"
#: Flow backends :func:`~ppl_rl.data.collect.flow_of_episode` runs (RAFT needs a model object).
IMPORT_FLOW_BACKENDS = ("dis", "farneback")
#: The backend of an import that names none the import runs: the run configuration's default
#: (``ppl_rl.config.DataConfig.flow_backend``, equal by test), written here so that this module does
#: not import the run configuration (which imports the data package to validate).
DEFAULT_FLOW_BACKEND = "dis"
#: Meta fields :class:`~ppl_rl.data.storage.DemoWriter` sets itself.
_WRITER_FIELDS = ("format", "format_version", "ppl_rl_version", "n_episodes", "n_steps", "episode_lengths",
                  "storage", "files", "checksum")
_DEMO_NAME = re.compile(r"^demo_(\d+)$")
#: Demo datasets the export writes itself (never copied from a source).
_PPL_DEMO_KEYS = (SKILL_ID_KEY, EXPERT_ACTION_KEY)
#: What a state-only folder's meta says of the prompt query's flow.
STATE_ONLY_FLOW = ("none: a state-only folder (no images, no flow); a prompt query that reads the flow "
                   "(method=ppl) has no source here, the text-only query (method=ppl_text) needs none")


class HDF5DataError(ConfigError):
    """An HDF5 file, or a demo folder, cannot be imported or exported as asked.

    Its message is one line naming the file and the problem. A :class:`~ppl_rl.config.ConfigError`
    (so a ``ValueError``), so that the recipes report it as ``error: <message>`` and exit with
    status 2 (:func:`ppl_rl.cli.run_cli`).
    """


def _h5py():
    try:
        import h5py
    except ImportError as err:
        raise ImportError("reading and writing HDF5 files needs h5py: pip install ppl_rl[hdf5]") from err
    return h5py


def _first_line(err: BaseException) -> str:
    return (str(err).splitlines() or [type(err).__name__])[0]


@contextlib.contextmanager
def _damage(where: str, what: str = "the file") -> Iterator[None]:
    """h5py's errors on a damaged file (OSError; KeyError for a damaged object header) as one line."""
    try:
        yield
    except HDF5DataError:
        raise
    except (OSError, KeyError) as err:
        raise HDF5DataError(f"{where}: cannot read {what} ({_first_line(err)}); the file is truncated or "
                            f"damaged there") from None


def _read(ds, where: str) -> np.ndarray:
    """The whole of dataset ``ds``; a damaged chunk is one line naming the file and the dataset."""
    with _damage(where, ds.name.lstrip("/")):
        return np.asarray(ds[()])


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, (bytes, np.bytes_)) else str(value)


def _json_attr(group, name: str, where: str) -> Any:
    if name not in group.attrs:
        return None
    raw = _text(group.attrs[name])
    try:
        return json.loads(raw)
    except json.JSONDecodeError as err:
        raise HDF5DataError(f"{where}: {group.name.lstrip('/')}.attrs[{name!r}] is not a JSON string "
                            f"({err.msg})") from None


def _copy_attrs(src, dst, skip: Sequence[str] = ()) -> None:
    """Every attribute of ``src`` onto ``dst`` with its own dtype and shape (strings stay as stored)."""
    for name in src.attrs:
        if name in skip:
            continue
        aid = src.attrs.get_id(name)
        dst.attrs.create(name, src.attrs[name], shape=aid.shape, dtype=aid.dtype)


def _folder_name(what: str, value: str) -> None:
    if not isinstance(value, str) or not value or value in (".", "..") or "/" in value or os.sep in value:
        raise HDF5DataError(f"{what} {value!r} must be a folder name (not empty, no '/')")


def _nonfinite(x: np.ndarray, at: str, allow: bool) -> dict | None:
    """``None`` when ``x`` is finite; else an error, or (``allow``) where the first bad value is."""
    if x.dtype.kind not in "fc":
        return None
    bad = ~np.isfinite(x)
    if not bad.any():
        return None
    first = np.argwhere(bad)[0]
    value = x[tuple(first)]
    column = f", column {int(first[1])}" if x.ndim > 1 else ""
    if not allow:
        raise HDF5DataError(f"{at} holds {int(bad.sum())} non-finite values, the first ({value}) at step "
                            f"{int(first[0])}{column}; fix the file, or pass allow_nonfinite=True "
                            f"(--allow-nonfinite) to import them as they are")
    return {"dataset": at.split(": ", 1)[-1], "count": int(bad.sum()), "first_step": int(first[0])}


# ----------------------------------------------------------------------------- import
@dataclass
class _Plan:
    """What :func:`import_hdf5` will read, settled before anything is written."""

    demos: list[str]
    lengths: list[int]
    state_keys: list[str]
    state_dims: list[int]
    image_key: str | None
    image_shape: tuple[int, int] | None
    action_dim: int
    instruction: str
    env_args: dict | None
    problem_info: dict | None
    record: dict | None
    #: Per demo: the state (float32 [T, S]), the actions (float32 [T, A]) and the expert's actions
    #: (or None), read and checked while planning: they are small.
    lowdim: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = field(default_factory=list)
    reuse_flow: list[bool] = field(default_factory=list)
    expert_actions: bool = False
    skill_ids: bool = False
    success: list[bool] | None = None
    nonfinite: list[dict] = field(default_factory=list)


def _demo_names(data, where: str) -> list[str]:
    h5py = _h5py()
    names = [k for k in data if _DEMO_NAME.match(k) and isinstance(data[k], h5py.Group)]
    if not names:
        raise HDF5DataError(f"{where}: no demo_<i> group under 'data' (members: {sorted(data.keys())[:10]})")
    return sorted(names, key=lambda k: int(k[5:]))


def _filtered(f, names: list[str], filter_key: str, where: str) -> list[str]:
    valid = sorted(f["mask"].keys()) if "mask" in f else []
    if filter_key not in valid:
        raise HDF5DataError(f"{where}: unknown filter key {filter_key!r}; "
                            f"valid: {valid or 'none (no mask group)'}")
    chosen = [_text(x) for x in _read(f["mask"][filter_key], where).reshape(-1)]
    missing = [n for n in chosen if n not in names]
    if missing:
        raise HDF5DataError(f"{where}: mask/{filter_key} names demos that 'data' lacks: {missing[:10]}")
    chosen = sorted(set(chosen), key=lambda k: int(k[5:]))
    if not chosen:
        raise HDF5DataError(f"{where}: mask/{filter_key} names no demo")
    return chosen


def _record(data, env_args: Any, where: str) -> dict | None:
    """The export record of a file :func:`export_hdf5` wrote (``data.attrs``, else ``env_args``)."""
    record = _json_attr(data, PPL_RECORD_KEY, where)
    if record is None:
        if not isinstance(env_args, dict) or PPL_RECORD_KEY not in env_args:
            return None
        record = env_args[PPL_RECORD_KEY]
    ok = (isinstance(record, dict) and record.get("format") == FORMAT_NAME
          and isinstance(record.get("meta"), dict) and isinstance(record.get("state_keys"), list)
          and (record.get("image_key") is None or isinstance(record.get("image_key"), str)))
    if not ok:
        raise HDF5DataError(f"{where}: data.attrs[{PPL_RECORD_KEY!r}] is not a ppl_rl export record "
                            f"(format, meta, state_keys, image_key)")
    return record


def _dataset(group, key: str, at: str, obs: bool):
    """``group[key]`` (a demo's ``actions``, or an obs key) when it is a dataset; else one line
    naming the demo, the key and what is there."""
    h5py = _h5py()
    if key not in group:
        if obs:
            raise HDF5DataError(f"{at} has no obs key {key!r}; available obs keys: {sorted(group.keys())}")
        raise HDF5DataError(f"{at} has no {key!r} dataset (members: {sorted(group.keys())})")
    obj = group[key]
    if not isinstance(obj, h5py.Dataset):
        members = sorted(obj.keys()) if isinstance(obj, h5py.Group) else []
        raise HDF5DataError(f"{at}/{'obs/' if obs else ''}{key} is a group, not a dataset (its members: "
                            f"{members[:10]}); give the key of an array [T, ...]")
    return obj


def _plan(f, where: str, state_keys, image_key, instruction, filter_key, image_size, flow_backend,
          allow_nonfinite: bool) -> _Plan:
    h5py = _h5py()
    data = f["data"]
    names = _demo_names(data, where)
    if filter_key is not None:
        names = _filtered(f, names, filter_key, where)
    env_args = _json_attr(data, "env_args", where)
    problem_info = _json_attr(data, "problem_info", where)
    record = _record(data, env_args, where)
    obs0 = data[names[0]].get("obs")
    available = sorted(obs0.keys()) if isinstance(obs0, h5py.Group) else []
    if state_keys is None:
        if record is None:
            raise HDF5DataError(f"{where}: no state keys given; obs keys of data/{names[0]}: {available}")
        state_keys = list(record["state_keys"])
    state_keys = [state_keys] if isinstance(state_keys, str) else list(state_keys)
    if not state_keys or not all(isinstance(k, str) and k for k in state_keys):
        raise HDF5DataError(f"{where}: state keys {state_keys!r} must be a non-empty list of obs keys "
                            f"(obs keys of data/{names[0]}: {available})")
    if len(set(state_keys)) != len(state_keys):
        raise HDF5DataError(f"{where}: state keys {state_keys} name a key twice")
    if image_key is None and record is not None:
        image_key = record["image_key"]
    if image_key is not None and image_key in state_keys:
        raise HDF5DataError(f"{where}: obs key {image_key!r} is given as the image key and as a state key")
    if instruction is None and record is not None and isinstance(record["meta"].get("instruction"), str):
        instruction = record["meta"]["instruction"]  # an export's (its problem_info may be the source's)
    if instruction is None:
        text = problem_info.get("language_instruction") if isinstance(problem_info, dict) else None
        if not isinstance(text, str) or not text.strip():
            raise HDF5DataError(f"{where}: no instruction: the file has no problem_info.language_instruction "
                                f"(LIBERO's); pass instruction=... (--instruction)")
        instruction = text
    elif not isinstance(instruction, str) or not instruction.strip():
        raise HDF5DataError(f"{where}: instruction {instruction!r} must be a non-empty string")

    plan = _Plan(demos=names, lengths=[], state_keys=state_keys, state_dims=[], image_key=image_key,
                 image_shape=None, action_dim=0, instruction=instruction, env_args=env_args,
                 problem_info=problem_info, record=record)
    dims, expert, ids, success = None, [], [], []
    first = f"data/{names[0]}"
    for name in names:
        demo = data[name]
        at = f"{where}: data/{name}"
        actions = _dataset(demo, "actions", at, obs=False)
        if "obs" not in demo or not isinstance(demo["obs"], h5py.Group):
            raise HDF5DataError(f"{at} has no 'obs' group (members: {sorted(demo.keys())})")
        obs = demo["obs"]
        columns = [_dataset(obs, key, at, obs=True) for key in state_keys]
        image = _dataset(obs, image_key, at, obs=True) if image_key is not None else None
        if actions.ndim != 2 or actions.dtype.kind not in "fiu":
            raise HDF5DataError(f"{at}/actions is {actions.dtype} {actions.shape}; expected numbers [T, A]")
        if image is not None and (image.ndim != 4 or image.shape[-1] != 3 or image.dtype != np.uint8):
            raise HDF5DataError(f"{at}/obs/{image_key} is {image.dtype} {image.shape}; "
                                f"expected [T, H, W, 3] uint8")
        here = []
        for key, x in zip(state_keys, columns):
            if x.ndim not in (1, 2) or x.dtype.kind not in "fiub":
                raise HDF5DataError(f"{at}/obs/{key} is {x.dtype} {x.shape}; a state key must be numbers "
                                    f"[T] or [T, d]")
            here.append(1 if x.ndim == 1 else int(x.shape[1]))
        t = int(actions.shape[0])
        rows = {"actions": t, **{f"obs/{k}": int(x.shape[0]) for k, x in zip(state_keys, columns)}}
        if image is not None:
            rows[f"obs/{image_key}"] = int(image.shape[0])
        if "num_samples" in demo.attrs:
            rows["num_samples"] = int(demo.attrs["num_samples"])
        if len(set(rows.values())) != 1:
            raise HDF5DataError(f"{at}: lengths differ: " + ", ".join(f"{k} {v}" for k, v in rows.items()))
        if t == 0:
            raise HDF5DataError(f"{at} is empty (0 steps)")
        if dims is None:
            dims, plan.action_dim = here, int(actions.shape[1])
            plan.image_shape = tuple(int(s) for s in image.shape[1:3]) if image is not None else None
        elif here != dims:
            raise HDF5DataError(f"{at}: state keys {state_keys} have {here} columns, {first}'s {dims} "
                                f"(a demo folder has one state layout)")
        elif int(actions.shape[1]) != plan.action_dim:
            raise HDF5DataError(f"{at}/actions has {actions.shape[1]} columns, {first}'s {plan.action_dim}")
        if image is not None:
            if min(image.shape[1:3]) < (1 if image_size is not None else 8):
                raise HDF5DataError(f"{at}/obs/{image_key} is {tuple(image.shape[1:3])} pixels, below the 8 the "
                                    f"flow needs" + ("" if image_size is not None else "; pass image_size to resize"))
            if image_size is None and tuple(image.shape[1:3]) != plan.image_shape:
                raise HDF5DataError(f"{at}/obs/{image_key} is {tuple(image.shape[1:3])} pixels, {first}'s "
                                    f"{plan.image_shape}; pass image_size to resize them all")
            side = (image_size, image_size) if image_size is not None else tuple(image.shape[1:3])
            flow = obs.get(FLOW_OBS_KEY)
            recorded_backend = record["meta"].get("env", {}).get("flow_backend") if record is not None else None
            same_backend = flow_backend is None or recorded_backend == flow_backend
            plan.reuse_flow.append(flow is not None and same_backend and tuple(flow.shape) == (t, 2, *side))
        has_expert = EXPERT_ACTION_KEY in demo and demo[EXPERT_ACTION_KEY].shape == actions.shape
        expert.append(has_expert)
        ids.append(SKILL_ID_KEY in demo and tuple(demo[SKILL_ID_KEY].shape) == (t,))
        if "rewards" in demo and demo["rewards"].shape == (t,):
            success.append(bool(_read(demo["rewards"], where)[-1] >= 1))
        # The low-dimensional arrays are read (and checked for NaN/Inf) now, before anything is written.
        parts = []
        for key, x in zip(state_keys, columns):
            values = _read(x, where)
            bad = _nonfinite(values, f"{at}/obs/{key}", allow_nonfinite)
            if bad:
                plan.nonfinite.append({"demo": name, **bad})
            parts.append(values.astype(np.float32).reshape(t, -1))
        act = _read(actions, where)
        bad = _nonfinite(act, f"{at}/actions", allow_nonfinite)
        if bad:
            plan.nonfinite.append({"demo": name, **bad})
        clean = None
        if has_expert:
            clean = _read(demo[EXPERT_ACTION_KEY], where)
            bad = _nonfinite(clean, f"{at}/{EXPERT_ACTION_KEY}", allow_nonfinite)
            if bad:
                plan.nonfinite.append({"demo": name, **bad})
            clean = clean.astype(np.float32)
        plan.lowdim.append((np.concatenate(parts, axis=1), act.astype(np.float32), clean))
        plan.lengths.append(t)
    plan.state_dims = dims
    plan.expert_actions = all(expert)
    plan.skill_ids = all(ids)
    plan.success = success if len(success) == len(names) else None
    return plan


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 ``[T, H, W, 3]`` -> ``[T, size, size, 3]`` (OpenCV area interpolation)."""
    import cv2

    if frames.shape[1:3] == (size, size):
        return frames
    return np.stack([cv2.resize(np.ascontiguousarray(x), (size, size), interpolation=cv2.INTER_AREA)
                     for x in frames])


def _read_episode(demo, plan: _Plan, i: int, image_size: int | None, backend: str, with_ids: bool,
                  where: str) -> TensorDict:
    """Demo ``i`` of ``plan`` as the TensorDict :meth:`DemoWriter.add_episode` takes."""
    t = plan.lengths[i]
    state, actions, expert = plan.lowdim[i]
    episode = TensorDict({STATE: torch.from_numpy(state), ACTION: torch.from_numpy(actions)}, batch_size=[t])
    if plan.image_key is not None:
        obs = demo["obs"]
        frames = _read(obs[plan.image_key], where)
        if image_size is not None:
            frames = _resize(frames, image_size)
        images = torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))
        if plan.reuse_flow[i]:
            flow = torch.from_numpy(_read(obs[FLOW_OBS_KEY], where))
        else:
            flow = flow_of_episode(images, backend)
        episode.set(IMAGE, images)
        episode.set(FLOW, flow)
    if plan.expert_actions:
        episode.set(EXPERT_ACTION, torch.from_numpy(expert))
    if with_ids:  # an export's own per-step skill ids
        episode.set(SKILL_ID, torch.from_numpy(_read(demo[SKILL_ID_KEY], where).astype(np.int64)))
    return episode


def _exact_in_folder(plan: _Plan, image_size: int | None) -> tuple[set[str], set[str]]:
    """The demo datasets and obs keys the folder gives back exactly (dtype included), and the
    export's own ``ppl_*`` entries: what the kept source need not hold."""
    top, obs = set(_PPL_DEMO_KEYS), {FLOW_OBS_KEY}
    top.add("actions")  # dropped below, per demo, when float32 cannot hold it
    obs.update(plan.state_keys)
    if plan.image_key is not None and (image_size is None or plan.image_shape == (image_size, image_size)):
        obs.add(plan.image_key)
    return top, obs


def _copy_masks(src, dst, names: Sequence[str]) -> None:
    """``src``'s masks onto ``dst``, each restricted to the demos ``names`` (unchanged: copied as is)."""
    if "mask" not in src:
        return
    mask = dst.create_group("mask")
    _copy_attrs(src["mask"], mask)
    for key in src["mask"]:
        item = src["mask"][key]
        named = [_text(x) for x in np.asarray(item[()]).reshape(-1)]
        kept = [n for n in named if n in names]
        if kept == named:
            src.copy(item, mask, key)
        else:  # a filtered import: the demos the folder holds
            mask.create_dataset(key, data=np.array(kept, dtype=item.dtype))


def _restrict_counts(data, lengths: Sequence[int]) -> None:
    """``total`` and ``num_demos`` of ``data``, where present, for the demos of ``lengths``."""
    for name, value in (("total", int(sum(lengths))), ("num_demos", len(lengths))):
        if name in data.attrs:
            _set_attr_like(data, name, value)


def _set_attr_like(group, name: str, value: Any) -> None:
    """Sets ``group.attrs[name]`` to ``value``, in the dtype it had when it exists."""
    if name in group.attrs:
        old = group.attrs[name]
        if np.asarray(old).shape == () and old == value:
            return
        dtype = group.attrs.get_id(name).dtype
        del group.attrs[name]
        group.attrs.create(name, value, dtype=dtype)
    else:
        group.attrs[name] = value


def _keep_source(f, target: Path, plan: _Plan, image_size: int | None, where: str) -> None:
    """Writes ``target``: every dataset and attribute of ``f`` the folder does not hold exactly, for
    the imported demos (the other demos of a filtered import are not kept; the masks are)."""
    h5py = _h5py()
    top, obs_keys = _exact_in_folder(plan, image_size)

    def exact(ds) -> bool:  # float32 [T, d]: what the folder stores, bit for bit
        return ds.dtype == np.float32 and ds.ndim == 2

    with _damage(where), h5py.File(target, "w") as out:
        _copy_attrs(f, out)
        for name in f:
            if name not in ("data", "mask"):
                f.copy(f[name], out, name)
        _copy_masks(f, out, plan.demos)
        data, src_data = out.create_group("data"), f["data"]
        _copy_attrs(src_data, data, skip=(PPL_RECORD_KEY,))
        _restrict_counts(data, plan.lengths)
        for name in src_data:
            src = src_data[name]
            if not (_DEMO_NAME.match(name) and isinstance(src, h5py.Group)):
                f.copy(src, data, name)
                continue
            if name not in plan.demos:
                continue
            demo = data.create_group(name)
            _copy_attrs(src, demo)
            for member in src:
                if member == "obs":
                    obs = demo.create_group("obs")
                    _copy_attrs(src["obs"], obs)
                    for key in src["obs"]:
                        item = src["obs"][key]
                        if key in obs_keys and (key == plan.image_key or key == FLOW_OBS_KEY or exact(item)):
                            continue
                        f.copy(item, obs, key)
                elif member in top and (member != "actions" or exact(src[member])):
                    continue
                else:
                    f.copy(src[member], demo, member)


def _fresh_meta(path: Path, plan: _Plan, suite: str, skill: str, skill_index: int, filter_key: str | None,
                image_size: int | None, backend: str) -> dict[str, Any]:
    """The meta of a folder imported from a file that :func:`export_hdf5` did not write."""
    env: dict[str, Any] = {}
    if plan.image_key is not None:
        height, width = (image_size, image_size) if image_size is not None else plan.image_shape
        env["image_size"] = height if height == width else [height, width]
    else:
        env["image_size"] = None
    env.update(state_dim=int(sum(plan.state_dims)), action_dim=int(plan.action_dim))
    if plan.image_key is not None:
        env.update(flow_backend=backend, flow_dtype="float16")
    meta = {
        "suite": suite,
        "skill": skill,
        "skill_index": skill_index,
        "instruction": plan.instruction,
        "env": env,
        "hdf5": {
            "path": str(path.resolve()),
            "filter_key": filter_key,
            "demos": list(plan.demos),
            "state_keys": list(plan.state_keys),
            "state_dims": [int(d) for d in plan.state_dims],
            "image_key": plan.image_key,
            "image_shape": [int(s) for s in plan.image_shape] if plan.image_shape is not None else None,
            "env_args": plan.env_args,
            "problem_info": plan.problem_info,
        },
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if plan.image_key is None:
        meta["flow_source"] = STATE_ONLY_FLOW
    if plan.success is not None:
        meta["episode_success"] = plan.success
    return meta


def _default_skill_index(suite: str, skill: str) -> int:
    from ppl_rl.envs.suites import get_suite, list_suites, suite_unavailable  # the env stack: only when needed

    # A registered suite whose install is missing here (LIBERO outside .venv-libero) cannot name its
    # skills' order: it counts as unregistered (0), as the docstring of import_hdf5 says.
    if suite in list_suites() and suite_unavailable(suite) is None:
        names = get_suite(suite).skill_names
        if skill in names:
            return names.index(skill)
    return 0


def import_hdf5(
    path: str | os.PathLike,
    out_root: str | os.PathLike,
    suite: str,
    skill: str,
    *,
    state_keys: Sequence[str] | None = None,
    image_key: str | None = None,
    instruction: str | None = None,
    filter_key: str | None = None,
    image_size: int | None = None,
    flow_backend: str | None = None,
    skill_index: int | None = None,
    allow_nonfinite: bool = False,
    keep_source: bool = True,
    overwrite: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Store the demos of a robomimic-format HDF5 file as the demo folder ``<out_root>/<suite>/<skill>``.

    Every check (the file, every selected demo's keys, shapes and lengths, the low-dimensional
    arrays' values, the instruction, the target folder) runs before anything is written; the
    folder is written atomically by :class:`~ppl_rl.data.storage.DemoWriter` (a temporary folder
    renamed at the end), so an error while reading the images (a damaged chunk) leaves nothing
    behind either, not even the suite folder.

    Args:
        path: the HDF5 file.
        out_root: demo root; the folder is ``<out_root>/<suite>/<skill>``.
        suite: suite name (any folder name; a registered suite's name for the lifelong recipes).
        skill: skill name (a folder name).
        state_keys: obs keys whose concatenation, in this order, is the state (a ``[T]`` key counts
            as one column). Defaults to the keys recorded in a file written by :func:`export_hdf5`;
            required otherwise.
        image_key: obs key of the camera, uint8 ``[T, H, W, 3]``. Defaults to the key recorded in an
            export; otherwise ``None`` imports a *state-only* folder (no image, no flow: robomimic's
            low-dim files), which only policies reading the state train on.
        instruction: the skill's instruction; wins over the file's ``problem_info.language_instruction``.
            One of the two is required.
        filter_key: import only the demos of ``mask/<filter_key>`` (e.g. ``"train"``). Default: all.
        image_size: resize images to ``image_size`` x ``image_size`` (OpenCV area interpolation) when
            they are of another size. Default ``None``: keep the file's size.
        flow_backend: optical-flow backend (``"dis"``, ``"farneback"``). Default ``None``: the backend
            recorded by :func:`export_hdf5`, else :data:`DEFAULT_FLOW_BACKEND`. A
            flow stored by the export is re-used when the backend and the image size are unchanged.
        skill_index: the stored ``SKILL_ID``. Default ``None``: the per-step ids of an export, else
            the skill's index in ``suite`` when ``suite`` is registered, installed here and holds
            ``skill``, else 0 (import LIBERO's files under ``.venv-libero``, or pass it).
        allow_nonfinite: import NaN/Inf in the actions or the state as they are (recorded in the
            meta's ``nonfinite``). Default False: refused, naming the demo, the key and the first step.
        keep_source: keep what the folder does not hold exactly in ``<folder>/source.hdf5``, so that
            :func:`export_hdf5` gives the source back (default True).
        overwrite: replace a non-empty folder. Default False (refuse).
        progress: show a progress bar over the demos.

    Returns:
        The meta dictionary written to the folder's ``meta.json``. For a file written by
        :func:`export_hdf5` it is the exported folder's (suite, skill, instruction, image size and
        flow backend as imported); otherwise it holds ``suite``, ``skill``, ``skill_index``,
        ``instruction``, ``env`` (image size, state and action sizes, flow backend), ``hdf5`` (the
        file, filter key, demo names, obs layout, ``env_args``, ``problem_info``, ``kept``: size and
        sha256 of ``source.hdf5``, or ``None``), ``episode_success`` (last reward >= 1: robomimic's
        and LIBERO's sparse success reward; absent when a demo has no rewards), ``flow_source``
        (state-only folders: what a flow-reading query would have to use), ``nonfinite`` (with
        ``allow_nonfinite``, where the file holds NaN/Inf) and ``created_utc``.

    Raises:
        HDF5DataError: the file is missing, not HDF5, truncated or damaged (a chunk that cannot be
            read), has no ``data`` group or no demo, a demo lacks ``actions`` or an obs key (or it
            is a group), an image is not ``[T, H, W, 3]`` uint8, lengths differ, an action or state
            value is NaN/Inf, the filter key is unknown, there is no instruction, or the folder is
            not empty and ``overwrite`` is False.
        ImportError: h5py is not installed (``pip install ppl_rl[hdf5]``).

    Example:
        >>> meta = import_hdf5("libero_object/pick_up_the_ketchup_demo.hdf5", "runs/demos", "libero_object",
        ...                    "pick_up_the_ketchup", state_keys=["ee_pos", "gripper_states"],
        ...                    image_key="agentview_rgb", image_size=64)  # doctest: +SKIP
        >>> meta["n_episodes"]  # doctest: +SKIP
        50
    """
    h5py = _h5py()
    path = Path(path)
    where = repr(str(path))
    if not path.is_file():
        raise HDF5DataError(f"no HDF5 file at {where}" + (" (a folder)" if path.is_dir() else ""))
    if not h5py.is_hdf5(str(path)):
        raise HDF5DataError(f"{where} is not an HDF5 file")
    _folder_name("suite", suite)
    _folder_name("skill", skill)
    if image_size is not None and (isinstance(image_size, bool) or not isinstance(image_size, int)
                                   or image_size < 8):
        raise HDF5DataError(f"image_size={image_size}: must be an integer >= 8 (or None: keep the file's)")
    if skill_index is not None and (isinstance(skill_index, bool) or not isinstance(skill_index, int)
                                    or skill_index < 0):
        raise HDF5DataError(f"skill_index={skill_index}: must be an integer >= 0 (or None)")
    if flow_backend is not None and flow_backend not in IMPORT_FLOW_BACKENDS:
        raise HDF5DataError(f"flow_backend={flow_backend}: must be one of {list(IMPORT_FLOW_BACKENDS)}")
    target = skill_dir(out_root, suite, skill)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise HDF5DataError(f"{where} cannot be opened as HDF5 ({_first_line(err)}); the file is truncated or "
                            f"damaged") from None
    with f:
        with _damage(where):
            if "data" not in f or not isinstance(f["data"], h5py.Group):
                raise HDF5DataError(f"{where} has no 'data' group (top level: {sorted(f.keys())}); "
                                    f"expected robomimic's layout data/demo_<i>/...")
            plan = _plan(f, where, state_keys, image_key, instruction, filter_key, image_size, flow_backend,
                         allow_nonfinite)
        try:
            check_target(target, overwrite)
        except FileExistsError as err:
            raise HDF5DataError(err.args[0]) from None
        record = plan.record
        recorded = record["meta"] if record is not None else {}
        recorded_backend = recorded.get("env", {}).get("flow_backend")
        backend = flow_backend or recorded_backend
        if backend not in IMPORT_FLOW_BACKENDS:
            backend = DEFAULT_FLOW_BACKEND
        explicit_index = skill_index is not None
        if skill_index is None and not (record is not None and plan.skill_ids):
            if "skill_index" in recorded:
                skill_index = int(recorded["skill_index"])
            else:
                skill_index = _default_skill_index(suite, skill)
        # An export of a folder that kept nothing (collected demos) is given back without a kept file.
        if record is not None and not (recorded.get("hdf5") or {}).get("kept"):
            keep_source = False
        demos = [f["data"][name] for name in plan.demos]
        with DemoWriter(target, capacity=sum(plan.lengths), overwrite=overwrite) as writer:
            for i, demo in enumerate(tqdm(demos, desc=skill, unit="demo", disable=not progress, leave=False)):
                with _damage(where, f"data/{plan.demos[i]}"):
                    episode = _read_episode(demo, plan, i, image_size, backend, skill_index is None, where)
                writer.add_episode(episode, skill_id=skill_index)
            kept = None
            if keep_source:
                side = writer.side_file(KEPT_FILE)
                _keep_source(f, side, plan, image_size, where)
                kept = {"file": KEPT_FILE, "bytes": side.stat().st_size, "sha256": sha256_file(side)}
            if record is not None:
                # The exported folder's meta, changed only where this import changed something.
                meta = {k: v for k, v in copy.deepcopy(recorded).items() if k not in _WRITER_FIELDS}
                meta.update(suite=suite, skill=skill, instruction=plan.instruction)
                if explicit_index:
                    meta["skill_index"] = int(skill_index)
                if plan.image_key is not None:
                    if image_size is not None and plan.image_shape != (image_size, image_size):
                        meta.setdefault("env", {})["image_size"] = image_size
                    if not all(plan.reuse_flow) and recorded_backend != backend:
                        meta.setdefault("env", {})["flow_backend"] = backend
                if isinstance(meta.get("hdf5"), dict) and "kept" in meta["hdf5"]:
                    meta["hdf5"]["kept"] = kept
            else:
                meta = _fresh_meta(path, plan, suite, skill, int(skill_index), filter_key, image_size, backend)
                meta["hdf5"]["kept"] = kept
            if plan.nonfinite:
                meta["nonfinite"] = plan.nonfinite
            return writer.finalize(meta)


# ----------------------------------------------------------------------------- export
def _episode_success(meta: dict[str, Any]) -> list[bool] | None:
    """Per-episode success as the folder says it, or ``None`` when it does not say."""
    n = int(meta["n_episodes"])
    success = meta.get("episode_success")
    if isinstance(success, list) and len(success) == n:
        return [bool(s) for s in success]
    if "expert_success_rate" in meta and "attempts" in meta:
        return [True] * n  # collect_demos keeps the expert's successful episodes only
    return None


def _layout(meta: dict[str, Any], state_dim: int, image_key: str | None,
            images: bool) -> tuple[list[str], list[int], str | None]:
    """Obs keys of the state (split back as imported) and of the image (``None``: state-only)."""
    source = meta.get("hdf5") if isinstance(meta.get("hdf5"), dict) else {}
    keys, dims = source.get("state_keys"), source.get("state_dims")
    if not (isinstance(keys, list) and isinstance(dims, list) and len(keys) == len(dims) and keys
            and sum(dims) == state_dim):
        keys, dims = [DEFAULT_STATE_KEY], [state_dim]
    if not images:
        return list(keys), [int(d) for d in dims], None
    image_key = image_key or source.get("image_key") or DEFAULT_IMAGE_KEY
    if image_key in keys or image_key == FLOW_OBS_KEY:
        raise HDF5DataError(f"image key {image_key!r} collides with a state obs key {keys + [FLOW_OBS_KEY]}")
    return list(keys), [int(d) for d in dims], image_key


def _kept_file(folder: Path, meta: dict[str, Any]) -> Path | None:
    """The folder's kept source file, checked against its size and sha256 in the meta."""
    kept = (meta.get("hdf5") or {}).get("kept") if isinstance(meta.get("hdf5"), dict) else None
    if not isinstance(kept, dict):
        return None
    path = folder / str(kept.get("file", KEPT_FILE))
    listed = f"listed in {str(folder / 'meta.json')!r}"
    if not path.is_file():
        raise HDF5DataError(f"{str(path)!r} is missing ({listed}); export without it by importing again with "
                            f"keep_source=False, or pass the source file (--source)")
    if path.stat().st_size != kept.get("bytes"):
        raise HDF5DataError(f"{str(path)!r} is truncated or altered: {path.stat().st_size} bytes, "
                            f"expected {kept.get('bytes')} ({listed})")
    if sha256_file(path) != kept.get("sha256"):
        raise HDF5DataError(f"{str(path)!r}: checksum mismatch (sha256 differs from {listed})")
    return path


def _check_source(src, where: str, names: list[str], lengths: list[int], data, state_keys, state_dims) -> None:
    """The source file holds the folder's demos: same names, lengths and (float32) values."""
    h5py = _h5py()
    if "data" not in src or not isinstance(src["data"], h5py.Group):
        raise HDF5DataError(f"{where} has no 'data' group: not the file this folder was imported from")
    start = 0
    for name, t in zip(names, lengths):
        rows = slice(start, start + t)
        start += t
        at = f"{where}: data/{name}"
        if name not in src["data"]:
            raise HDF5DataError(f"{at} is missing: not the file this folder was imported from")
        demo = src["data"][name]
        if "actions" in demo:
            values = _read(demo["actions"], where)
            if values.shape[0] != t or not np.array_equal(values.astype(np.float32), data[ACTION][rows].numpy()):
                raise HDF5DataError(f"{at}/actions differs from the folder's actions: not the file this folder "
                                    f"was imported from")
        col = 0
        for key, d in zip(state_keys, state_dims):
            if "obs" in demo and key in demo["obs"]:
                values = _read(demo["obs"][key], where).astype(np.float32).reshape(-1, d)
                if values.shape[0] != t or not np.array_equal(values, data[STATE][rows, col:col + d].numpy()):
                    raise HDF5DataError(f"{at}/obs/{key} differs from the folder's state: not the file this "
                                        f"folder was imported from")
            col += d


def export_hdf5(
    demo_folder: str | os.PathLike,
    path: str | os.PathLike,
    *,
    image_key: str | None = None,
    source: str | os.PathLike | None = None,
    store_flow: bool | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write a demo folder as a robomimic-format HDF5 file (see the module docstring).

    With a source (the folder's kept ``source.hdf5``, or ``source``), the file is that source,
    restricted to the folder's demos, every dataset and attribute bit for bit with its dtype;
    what the kept source leaves out because the folder holds it exactly (float32 state keys and
    actions, the images as imported) is written from the folder in its source dtype. Without one
    (collected demos), per demo: ``actions``, ``obs/<state key(s)>`` (the state, split back into the
    keys it was imported from, else one key ``state``), ``obs/<image_key>`` (uint8 ``[T, H, W, 3]``;
    none for a state-only folder), ``rewards`` (float32: 1 on the last step of an episode the
    folder says succeeded, 0 elsewhere; all zeros when the folder does not say), ``dones`` (uint8:
    1 on the last step, as in LIBERO's files), attr ``num_samples``; ``data`` gets ``total``,
    ``num_demos``, ``env_args`` (``env_name``/``env_kwargs`` from the meta) and ``problem_info``
    (with the instruction as ``language_instruction``). No ``states``: the folder has no simulator
    states. Always: the ``ppl_*`` entries that make the import of the export lossless. Masks are
    the source's, restricted to the folder's demos; a folder imported without a kept source through
    a filter key gets ``mask/<filter_key>`` naming all of them.

    The file is written to a temporary file beside ``path`` and moved into place at the end.

    Args:
        demo_folder: a skill folder (``<root>/<suite>/<skill>``).
        path: the HDF5 file to write.
        image_key: obs key of the image. Default: the key the folder was imported from, else
            ``"agentview_rgb"`` (LIBERO's).
        source: the HDF5 file the folder was imported from, for a folder that kept none
            (``keep_source=False``, or imported by an older version). Its demos must hold the
            folder's actions and state. Default: the kept one, if any.
        store_flow: write ``obs/ppl_flow``: ``None`` (default) for the demos whose stored flow
            recomputation would not give back bit for bit; ``True`` for every demo; ``False`` never.
        overwrite: replace an existing file. Default False (refuse).
        progress: show a progress bar over the demos.

    Returns:
        The path written.

    Raises:
        HDF5DataError: the folder (or its kept source) is missing, incomplete or damaged, ``source``
            is not the file the folder was imported from, or ``path`` exists and ``overwrite`` is
            False, or is a folder.
        ImportError: h5py is not installed (``pip install ppl_rl[hdf5]``).

    Example:
        >>> export_hdf5("runs/demos/tabletop/grasp_cube", "grasp_cube.hdf5")  # doctest: +SKIP
        PosixPath('grasp_cube.hdf5')
    """
    h5py = _h5py()
    path = Path(path)
    folder = Path(demo_folder)
    try:
        data, meta = open_demo_folder(folder)
    except DemoDatasetError as err:
        raise HDF5DataError(_first_line(err)) from None
    if path.is_dir():
        raise HDF5DataError(f"{str(path)!r} is a folder; give the HDF5 file to write")
    if path.exists() and not overwrite:
        raise HDF5DataError(f"{str(path)!r} exists; pass overwrite=True (--overwrite) to replace it")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise HDF5DataError(f"cannot write {str(path)!r}: {str(parent)!r} is a file")
            break
    lengths = [int(n) for n in meta.get("episode_lengths", [])]
    if sum(lengths) != int(meta["n_steps"]) or len(lengths) != int(meta["n_episodes"]):
        raise HDF5DataError(f"{str(folder)!r}: episode_lengths of meta.json do not add up to n_steps")
    images = has_images(data)
    state_dim = int(data[STATE].shape[-1])
    state_keys, state_dims, image_key = _layout(meta, state_dim, image_key, images)
    success = _episode_success(meta)
    info = meta.get("hdf5") if isinstance(meta.get("hdf5"), dict) else {}
    names = info.get("demos")
    if not (isinstance(names, list) and len(names) == len(lengths) and len(set(names)) == len(names)
            and all(isinstance(n, str) and _DEMO_NAME.match(n) for n in names)):
        names = [f"demo_{i}" for i in range(len(lengths))]
    if source is not None:
        source = Path(source)
        if not source.is_file() or not h5py.is_hdf5(str(source)):
            raise HDF5DataError(f"source={str(source)!r}: no HDF5 file there")
    else:
        source = _kept_file(folder, meta)
    backend = meta.get("env", {}).get("flow_backend")
    has_expert = EXPERT_ACTION in data.keys(True, True)
    descriptive = {k: v for k, v in meta.items() if k not in _WRITER_FIELDS}
    record = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "meta": descriptive,
              "state_keys": state_keys, "state_dims": state_dims, "image_key": image_key}

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    src = None
    try:
        if source is not None:
            swhere = repr(str(source))
            try:
                src = h5py.File(source, "r")
            except OSError as err:
                raise HDF5DataError(f"{swhere} cannot be opened as HDF5 ({_first_line(err)}); the file is "
                                    f"truncated or damaged") from None
            with _damage(swhere):
                _check_source(src, swhere, names, lengths, data, state_keys, state_dims)
        with h5py.File(tmp, "w") as f, _damage(repr(str(source)) if source is not None else repr(str(tmp))):
            grp = f.create_group("data")
            if src is not None:
                _copy_attrs(src, f)
                for name in src:
                    if name not in ("data", "mask"):
                        src.copy(src[name], f, name)
                _copy_attrs(src["data"], grp, skip=(PPL_RECORD_KEY,))
                for name in src["data"]:
                    if not _DEMO_NAME.match(name) or not isinstance(src["data"][name], h5py.Group):
                        src.copy(src["data"][name], grp, name)
            start = 0
            for i, (name, t) in enumerate(tqdm(list(zip(names, lengths)), desc=path.name, unit="demo",
                                               disable=not progress, leave=False)):
                rows = slice(start, start + t)
                start += t
                demo = grp.create_group(name)
                original = src["data"][name] if src is not None else None
                if original is not None:
                    _copy_attrs(original, demo)
                    for member in original:
                        if member == "obs":
                            _copy_attrs(original["obs"], demo.create_group("obs"))
                            for key in original["obs"]:
                                if key != FLOW_OBS_KEY:
                                    src.copy(original["obs"][key], demo["obs"], key)
                        elif member not in _PPL_DEMO_KEYS:
                            src.copy(original[member], demo, member)
                obs = demo["obs"] if "obs" in demo else demo.create_group("obs")
                state = np.ascontiguousarray(data[STATE][rows].numpy())
                col = 0
                for key, d in zip(state_keys, state_dims):
                    if key not in obs:
                        obs.create_dataset(key, data=state[:, col:col + d])
                    col += d
                if images:
                    frames = data[IMAGE][rows].contiguous()
                    if image_key not in obs:
                        obs.create_dataset(image_key, data=np.ascontiguousarray(frames.permute(0, 2, 3, 1).numpy()))
                    flow = data[FLOW][rows].contiguous()
                    keep = store_flow
                    if keep is None:
                        keep = backend not in IMPORT_FLOW_BACKENDS or not torch.equal(
                            flow_of_episode(frames, backend).to(flow.dtype), flow)
                    if keep:
                        obs.create_dataset(FLOW_OBS_KEY, data=flow.numpy())
                if "actions" not in demo:
                    demo.create_dataset("actions", data=data[ACTION][rows].numpy())
                if original is None:
                    rewards = np.zeros(t, dtype=np.float32)
                    if success is not None and success[i]:
                        rewards[-1] = 1.0
                    dones = np.zeros(t, dtype=np.uint8)
                    dones[-1] = 1
                    demo.create_dataset("rewards", data=rewards)
                    demo.create_dataset("dones", data=dones)
                demo.create_dataset(SKILL_ID_KEY, data=data[SKILL_ID][rows].numpy().astype(np.int64))
                if has_expert:
                    demo.create_dataset(EXPERT_ACTION_KEY, data=data[EXPERT_ACTION][rows].numpy())
                if src is None:
                    demo.attrs["num_samples"] = t
            instruction = meta.get("instruction")
            if src is not None:
                # The source as it was, for the folder's demos; its instruction follows the folder's.
                _restrict_counts(grp, lengths)
                _copy_masks(src, f, names)
                problem_info = _json_attr(grp, "problem_info", repr(str(source)))
                if instruction and isinstance(problem_info, dict) and \
                        problem_info.get("language_instruction") != instruction:
                    _set_attr_like(grp, "problem_info", json.dumps({**problem_info,
                                                                    "language_instruction": instruction}))
            else:
                grp.attrs["total"] = int(sum(lengths))
                grp.attrs["num_demos"] = len(lengths)
                env_args = info.get("env_args") if isinstance(info.get("env_args"), dict) else {
                    "env_name": meta.get("skill", ""), "env_kwargs": meta.get("env", {})}
                grp.attrs["env_args"] = json.dumps(env_args)
                problem_info = copy.deepcopy(info["problem_info"]) if isinstance(info.get("problem_info"), dict) else {}
                if instruction:
                    problem_info["language_instruction"] = instruction
                grp.attrs["problem_info"] = json.dumps(problem_info)
                if isinstance(info.get("filter_key"), str) and info["filter_key"]:
                    f.create_dataset(f"mask/{info['filter_key']}", data=np.array(names, dtype="S"))
            grp.attrs[PPL_RECORD_KEY] = json.dumps(record)
        os.replace(tmp, path)
    finally:
        if src is not None:
            src.close()
        if tmp.exists():
            tmp.unlink()
    return path
