"""Import and export of robomimic-format HDF5 demonstrations (robomimic, MimicGen, LIBERO).

The layout, as robomimic documents it (``docs/datasets/overview.md``, "Dataset Structure") and as
LIBERO writes it (``scripts/create_dataset.py``)::

    data/                    group; attrs ``total`` (steps in the file), ``env_args`` (a JSON string:
                             ``env_name``, ``type``, ``env_kwargs``); LIBERO adds ``problem_info``
                             (JSON holding ``language_instruction``), ``env_name``, ``num_demos``, ...
      demo_<i>/              one group per trajectory; attr ``num_samples`` (its length T)
        actions              [T, A]
        obs/<key>            [T, ...]: low-dimensional keys [T, d] (robomimic: ``robot0_eef_pos``,
                             ``robot0_gripper_qpos``, ``object``; LIBERO: ``ee_pos``, ``ee_ori``,
                             ``gripper_states``, ``joint_states``), images [T, H, W, 3] uint8
                             (``agentview_image``; LIBERO: ``agentview_rgb``, ``eye_in_hand_rgb``)
        next_obs/<key>       robomimic only (LIBERO's files have none); not read
        rewards, dones       [T]
        states               [T, D] flattened simulator states; not read
    mask/<filter_key>        demo names as byte strings (``np.array(names, dtype="S")``, as robomimic's
                             ``file_utils.create_hdf5_filter_key`` writes them), e.g. ``mask/train``,
                             ``mask/valid``

Demos are read in robomimic's order, by the integer after ``demo_`` (``SequenceDataset.
load_demo_info`` in ``robomimic/utils/dataset.py``), all of them or those a filter key names.

:func:`import_hdf5` writes one ppl_rl demo folder (:class:`~ppl_rl.data.storage.DemoWriter`): the
state is the chosen obs keys concatenated in the given order (float32), the image is the chosen
image key channels-first, resized when asked, and the flow is computed from those images by
:func:`~ppl_rl.data.collect.flow_of_episode`, as collection computes it. Images are taken as stored:
LIBERO's are rendered upside down (``data.attrs["macros_image_convention"] == "opengl"``) and stay so.

:func:`export_hdf5` writes any demo folder in that layout. Beside the standard datasets it writes
what the layout has no place for, under names robomimic and LIBERO readers never ask for:
``env_args["ppl_rl"]`` (the folder's meta and the obs layout), ``demo_<i>/ppl_skill_id``,
``demo_<i>/ppl_expert_actions`` (when the folder stores the expert's clean actions) and
``demo_<i>/obs/ppl_flow`` (float16 ``[T, 2, H, W]``, only for a demo whose stored flow is not what
recomputing it from the images gives bit for bit; recomputation is deterministic on one machine).
Importing an export therefore gives back the same arrays, bit for bit (the same checksum), and the
same meta. No ``next_obs`` is written (as in LIBERO's files): robomimic reads such a file with
``hdf5_load_next_obs=False``.

Bad input is refused with one :class:`HDF5DataError` line before anything is written.
"""

from __future__ import annotations

import copy
import datetime
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from ppl_rl.config import ConfigError, DataConfig
from ppl_rl.data.collect import flow_of_episode
from ppl_rl.data.storage import (
    FORMAT_NAME,
    FORMAT_VERSION,
    DemoDatasetError,
    DemoWriter,
    check_target,
    open_demo_folder,
    skill_dir,
)
from ppl_rl.keys import ACTION, EXPERT_ACTION, FLOW, IMAGE, SKILL_ID, STATE

__all__ = ["HDF5DataError", "export_hdf5", "import_hdf5"]

#: Key of ``env_args`` that carries a ppl_rl folder's meta and obs layout.
PPL_RECORD_KEY = "ppl_rl"
#: Obs key of the stored flow (only where recomputing it would not give it back).
FLOW_OBS_KEY = "ppl_flow"
#: Demo datasets of the per-step skill index and of the expert's clean actions.
SKILL_ID_KEY = "ppl_skill_id"
EXPERT_ACTION_KEY = "ppl_expert_actions"
#: Names used by :func:`export_hdf5` for a folder that was not imported from HDF5.
DEFAULT_IMAGE_KEY = "agentview_rgb"
DEFAULT_STATE_KEY = "state"
#: Flow backends :func:`~ppl_rl.data.collect.flow_of_episode` runs (RAFT needs a model object).
IMPORT_FLOW_BACKENDS = ("dis", "farneback")
#: Meta fields :class:`~ppl_rl.data.storage.DemoWriter` sets itself.
_WRITER_FIELDS = ("format", "format_version", "ppl_rl_version", "n_episodes", "n_steps", "episode_lengths",
                  "storage", "files", "checksum")
_DEMO_NAME = re.compile(r"^demo_(\d+)$")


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


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, (bytes, np.bytes_)) else str(value)


def _json_attr(group, name: str, where: str) -> Any:
    if name not in group.attrs:
        return None
    raw = _text(group.attrs[name])
    try:
        return json.loads(raw)
    except json.JSONDecodeError as err:
        raise HDF5DataError(f"{where}: data.attrs[{name!r}] is not a JSON string ({err.msg})") from None


def _folder_name(what: str, value: str) -> None:
    if not isinstance(value, str) or not value or value in (".", "..") or "/" in value or os.sep in value:
        raise HDF5DataError(f"{what} {value!r} must be a folder name (not empty, no '/')")


# ----------------------------------------------------------------------------- import
@dataclass
class _Plan:
    """What :func:`import_hdf5` will read, settled before anything is written."""

    demos: list[str]
    lengths: list[int]
    state_keys: list[str]
    state_dims: list[int]
    image_key: str
    image_shape: tuple[int, int]
    action_dim: int
    instruction: str
    env_args: dict | None
    problem_info: dict | None
    record: dict | None
    reuse_flow: list[bool] = field(default_factory=list)
    expert_actions: bool = False
    skill_ids: bool = False
    success: list[bool] | None = None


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
    chosen = [_text(x) for x in np.asarray(f["mask"][filter_key][()]).reshape(-1)]
    missing = [n for n in chosen if n not in names]
    if missing:
        raise HDF5DataError(f"{where}: mask/{filter_key} names demos that 'data' lacks: {missing[:10]}")
    chosen = sorted(set(chosen), key=lambda k: int(k[5:]))
    if not chosen:
        raise HDF5DataError(f"{where}: mask/{filter_key} names no demo")
    return chosen


def _record(env_args: Any, where: str) -> dict | None:
    if not isinstance(env_args, dict) or PPL_RECORD_KEY not in env_args:
        return None
    record = env_args[PPL_RECORD_KEY]
    ok = (isinstance(record, dict) and record.get("format") == FORMAT_NAME
          and isinstance(record.get("meta"), dict) and isinstance(record.get("state_keys"), list)
          and isinstance(record.get("image_key"), str))
    if not ok:
        raise HDF5DataError(f"{where}: env_args[{PPL_RECORD_KEY!r}] is not a ppl_rl export record "
                            f"(format, meta, state_keys, image_key)")
    return record


def _plan(f, where: str, state_keys, image_key, instruction, filter_key, image_size, flow_backend) -> _Plan:
    h5py = _h5py()
    data = f["data"]
    names = _demo_names(data, where)
    if filter_key is not None:
        names = _filtered(f, names, filter_key, where)
    env_args = _json_attr(data, "env_args", where)
    problem_info = _json_attr(data, "problem_info", where)
    record = _record(env_args, where)
    obs0 = data[names[0]].get("obs")
    available = sorted(obs0.keys()) if isinstance(obs0, h5py.Group) else []
    if state_keys is None:
        if record is None:
            raise HDF5DataError(f"{where}: no state keys given; obs keys of {names[0]}: {available}")
        state_keys = list(record["state_keys"])
    state_keys = [state_keys] if isinstance(state_keys, str) else list(state_keys)
    if not state_keys or not all(isinstance(k, str) and k for k in state_keys):
        raise HDF5DataError(f"{where}: state keys {state_keys!r} must be a non-empty list of obs keys "
                            f"(obs keys of {names[0]}: {available})")
    if len(set(state_keys)) != len(state_keys):
        raise HDF5DataError(f"{where}: state keys {state_keys} name a key twice")
    if image_key is None:
        if record is None:
            raise HDF5DataError(f"{where}: no image key given; obs keys of {names[0]}: {available}")
        image_key = record["image_key"]
    if instruction is None:
        text = problem_info.get("language_instruction") if isinstance(problem_info, dict) else None
        if not isinstance(text, str) or not text.strip():
            raise HDF5DataError(f"{where}: no instruction: the file has no problem_info.language_instruction "
                                f"(LIBERO's); pass instruction=... (--instruction)")
        instruction = text
    elif not isinstance(instruction, str) or not instruction.strip():
        raise HDF5DataError(f"{where}: instruction {instruction!r} must be a non-empty string")

    lengths, dims, reuse_flow, expert, ids, success = [], None, [], [], [], []
    image_shape = action_dim = None
    for name in names:
        demo = data[name]
        at = f"{where}: {name}"
        if "actions" not in demo or not isinstance(demo["actions"], h5py.Dataset):
            raise HDF5DataError(f"{at} has no 'actions' dataset (members: {sorted(demo.keys())})")
        if "obs" not in demo or not isinstance(demo["obs"], h5py.Group):
            raise HDF5DataError(f"{at} has no 'obs' group (members: {sorted(demo.keys())})")
        obs, actions = demo["obs"], demo["actions"]
        keys_here = sorted(obs.keys())
        for key in [*state_keys, image_key]:
            if key not in obs or not isinstance(obs[key], h5py.Dataset):
                raise HDF5DataError(f"{at} has no obs key {key!r}; available obs keys: {keys_here}")
        if actions.ndim != 2 or actions.dtype.kind not in "fiu":
            raise HDF5DataError(f"{at}/actions is {actions.dtype} {actions.shape}; expected numbers [T, A]")
        image = obs[image_key]
        if image.ndim != 4 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise HDF5DataError(f"{at}/obs/{image_key} is {image.dtype} {image.shape}; "
                                f"expected [T, H, W, 3] uint8")
        here = []
        for key in state_keys:
            x = obs[key]
            if x.ndim not in (1, 2) or x.dtype.kind not in "fiub":
                raise HDF5DataError(f"{at}/obs/{key} is {x.dtype} {x.shape}; a state key must be numbers "
                                    f"[T] or [T, d]")
            here.append(1 if x.ndim == 1 else int(x.shape[1]))
        t = int(actions.shape[0])
        rows = {"actions": t, **{f"obs/{k}": int(obs[k].shape[0]) for k in (*state_keys, image_key)}}
        if "num_samples" in demo.attrs:
            rows["num_samples"] = int(demo.attrs["num_samples"])
        if len(set(rows.values())) != 1:
            raise HDF5DataError(f"{at}: lengths differ: " + ", ".join(f"{k} {v}" for k, v in rows.items()))
        if t == 0:
            raise HDF5DataError(f"{at} is empty (0 steps)")
        first = names[0]
        if dims is None:
            dims, action_dim = here, int(actions.shape[1])
            image_shape = tuple(int(s) for s in image.shape[1:3])
        elif here != dims:
            raise HDF5DataError(f"{at}: state keys {state_keys} have {here} columns, {first}'s {dims} "
                                f"(a demo folder has one state layout)")
        elif int(actions.shape[1]) != action_dim:
            raise HDF5DataError(f"{at}/actions has {actions.shape[1]} columns, {first}'s {action_dim}")
        if min(image.shape[1:3]) < (1 if image_size is not None else 8):
            raise HDF5DataError(f"{at}/obs/{image_key} is {tuple(image.shape[1:3])} pixels, below the 8 the "
                                f"flow needs" + ("" if image_size is not None else "; pass image_size to resize"))
        if image_size is None and tuple(image.shape[1:3]) != image_shape:
            raise HDF5DataError(f"{at}/obs/{image_key} is {tuple(image.shape[1:3])} pixels, {first}'s "
                                f"{image_shape}; pass image_size to resize them all")
        side = (image_size, image_size) if image_size is not None else tuple(image.shape[1:3])
        flow = obs.get(FLOW_OBS_KEY)
        recorded_backend = record["meta"].get("env", {}).get("flow_backend") if record is not None else None
        same_backend = flow_backend is None or recorded_backend == flow_backend
        reuse_flow.append(flow is not None and same_backend and tuple(flow.shape) == (t, 2, *side))
        expert.append(EXPERT_ACTION_KEY in demo and demo[EXPERT_ACTION_KEY].shape == actions.shape)
        ids.append(SKILL_ID_KEY in demo and tuple(demo[SKILL_ID_KEY].shape) == (t,))
        if "rewards" in demo and demo["rewards"].shape == (t,):
            success.append(bool(np.asarray(demo["rewards"][-1]) >= 1))
        lengths.append(t)
    return _Plan(demos=names, lengths=lengths, state_keys=state_keys, state_dims=dims, image_key=image_key,
                 image_shape=image_shape, action_dim=action_dim, instruction=instruction, env_args=env_args,
                 problem_info=problem_info, record=record, reuse_flow=reuse_flow, expert_actions=all(expert),
                 skill_ids=all(ids), success=success if len(success) == len(names) else None)


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 ``[T, H, W, 3]`` -> ``[T, size, size, 3]`` (OpenCV area interpolation)."""
    import cv2

    if frames.shape[1:3] == (size, size):
        return frames
    return np.stack([cv2.resize(np.ascontiguousarray(x), (size, size), interpolation=cv2.INTER_AREA)
                     for x in frames])


def _read_episode(demo, plan: _Plan, i: int, image_size: int | None, backend: str,
                  with_ids: bool) -> TensorDict:
    """Demo ``i`` of ``plan`` as the TensorDict :meth:`DemoWriter.add_episode` takes."""
    obs, t = demo["obs"], plan.lengths[i]
    columns = [np.asarray(obs[k][()], dtype=np.float32).reshape(t, -1) for k in plan.state_keys]
    state = np.concatenate(columns, axis=1)
    frames = np.asarray(obs[plan.image_key][()])
    if image_size is not None:
        frames = _resize(frames, image_size)
    images = torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))
    if plan.reuse_flow[i]:
        flow = torch.from_numpy(np.asarray(obs[FLOW_OBS_KEY][()]))
    else:
        flow = flow_of_episode(images, backend)
    episode = TensorDict({
        STATE: torch.from_numpy(state),
        IMAGE: images,
        FLOW: flow,
        ACTION: torch.from_numpy(np.asarray(demo["actions"][()], dtype=np.float32)),
    }, batch_size=[t])
    if plan.expert_actions:
        expert = np.asarray(demo[EXPERT_ACTION_KEY][()], dtype=np.float32)
        episode.set(EXPERT_ACTION, torch.from_numpy(expert))
    if with_ids:  # an export's own per-step skill ids
        episode.set(SKILL_ID, torch.from_numpy(np.asarray(demo[SKILL_ID_KEY][()], dtype=np.int64)))
    return episode


def _fresh_meta(path: Path, plan: _Plan, suite: str, skill: str, skill_index: int, filter_key: str | None,
                image_size: int | None, backend: str) -> dict[str, Any]:
    """The meta of a folder imported from a file that :func:`export_hdf5` did not write."""
    height, width = (image_size, image_size) if image_size is not None else plan.image_shape
    meta = {
        "suite": suite,
        "skill": skill,
        "skill_index": skill_index,
        "instruction": plan.instruction,
        "env": {
            "image_size": height if height == width else [height, width],
            "state_dim": int(sum(plan.state_dims)),
            "action_dim": int(plan.action_dim),
            "flow_backend": backend,
            "flow_dtype": "float16",
        },
        "hdf5": {
            "path": str(path.resolve()),
            "filter_key": filter_key,
            "demos": list(plan.demos),
            "state_keys": list(plan.state_keys),
            "state_dims": [int(d) for d in plan.state_dims],
            "image_key": plan.image_key,
            "image_shape": [int(s) for s in plan.image_shape],
            "env_args": plan.env_args,
            "problem_info": plan.problem_info,
        },
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if plan.success is not None:
        meta["episode_success"] = plan.success
    return meta


def _default_skill_index(suite: str, skill: str) -> int:
    from ppl_rl.envs.suites import get_suite, list_suites  # the env stack: only when needed

    if suite in list_suites():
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
    overwrite: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Store the demos of a robomimic-format HDF5 file as the demo folder ``<out_root>/<suite>/<skill>``.

    Every check (the file, every selected demo's keys, shapes and lengths, the instruction, the
    target folder) runs before anything is written; the folder is written atomically by
    :class:`~ppl_rl.data.storage.DemoWriter`.

    Args:
        path: the HDF5 file.
        out_root: demo root; the folder is ``<out_root>/<suite>/<skill>``.
        suite: suite name (any folder name; a registered suite's name for the lifelong recipes).
        skill: skill name (a folder name).
        state_keys: obs keys whose concatenation, in this order, is the state (a ``[T]`` key counts
            as one column). Defaults to the keys recorded in a file written by :func:`export_hdf5`;
            required otherwise.
        image_key: obs key of the camera, uint8 ``[T, H, W, 3]``. Defaults as ``state_keys``.
        instruction: the skill's instruction; wins over the file's ``problem_info.language_instruction``.
            One of the two is required.
        filter_key: import only the demos of ``mask/<filter_key>`` (e.g. ``"train"``). Default: all.
        image_size: resize images to ``image_size`` x ``image_size`` (OpenCV area interpolation) when
            they are of another size. Default ``None``: keep the file's size.
        flow_backend: optical-flow backend (``"dis"``, ``"farneback"``). Default ``None``: the backend
            recorded by :func:`export_hdf5`, else :attr:`ppl_rl.config.DataConfig.flow_backend`. A
            flow stored by the export is re-used when the backend and the image size are unchanged.
        skill_index: the stored ``SKILL_ID``. Default ``None``: the per-step ids of an export, else
            the skill's index in ``suite`` when ``suite`` is registered and holds ``skill``, else 0.
        overwrite: replace a non-empty folder. Default False (refuse).
        progress: show a progress bar over the demos.

    Returns:
        The meta dictionary written to the folder's ``meta.json``. For a file written by
        :func:`export_hdf5` it is the exported folder's (suite, skill, instruction, image size and
        flow backend as imported); otherwise it holds ``suite``, ``skill``, ``skill_index``,
        ``instruction``, ``env`` (image size, state and action sizes, flow backend), ``hdf5`` (the
        file, filter key, demo names, obs layout, ``env_args``, ``problem_info``),
        ``episode_success`` (last reward >= 1: robomimic's and LIBERO's sparse success reward;
        absent when a demo has no rewards) and ``created_utc``.

    Raises:
        HDF5DataError: the file is missing or not HDF5, has no ``data`` group or no demo, a demo
            lacks ``actions`` or an obs key, an image is not ``[T, H, W, 3]`` uint8, lengths differ,
            the filter key is unknown, there is no instruction, or the folder is not empty and
            ``overwrite`` is False.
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
    with h5py.File(path, "r") as f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise HDF5DataError(f"{where} has no 'data' group (top level: {sorted(f.keys())}); "
                                f"expected robomimic's layout data/demo_<i>/...")
        plan = _plan(f, where, state_keys, image_key, instruction, filter_key, image_size, flow_backend)
        try:
            check_target(target, overwrite)
        except FileExistsError as err:
            raise HDF5DataError(err.args[0]) from None
        record = plan.record
        recorded = record["meta"] if record is not None else {}
        recorded_backend = recorded.get("env", {}).get("flow_backend")
        backend = flow_backend or recorded_backend
        if backend not in IMPORT_FLOW_BACKENDS:
            backend = DataConfig.flow_backend
        explicit_index = skill_index is not None
        if skill_index is None and not (record is not None and plan.skill_ids):
            if "skill_index" in recorded:
                skill_index = int(recorded["skill_index"])
            else:
                skill_index = _default_skill_index(suite, skill)
        demos = [f["data"][name] for name in plan.demos]
        with DemoWriter(target, capacity=sum(plan.lengths), overwrite=overwrite) as writer:
            for i, demo in enumerate(tqdm(demos, desc=skill, unit="demo", disable=not progress, leave=False)):
                episode = _read_episode(demo, plan, i, image_size, backend, with_ids=skill_index is None)
                writer.add_episode(episode, skill_id=skill_index)
            if record is not None:
                # The exported folder's meta, changed only where this import changed something.
                meta = {k: v for k, v in copy.deepcopy(recorded).items() if k not in _WRITER_FIELDS}
                meta.update(suite=suite, skill=skill, instruction=plan.instruction)
                if explicit_index:
                    meta["skill_index"] = int(skill_index)
                if image_size is not None and plan.image_shape != (image_size, image_size):
                    meta.setdefault("env", {})["image_size"] = image_size
                if not all(plan.reuse_flow) and recorded_backend != backend:
                    meta.setdefault("env", {})["flow_backend"] = backend
            else:
                meta = _fresh_meta(path, plan, suite, skill, int(skill_index), filter_key, image_size,
                                   backend)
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


def _layout(meta: dict[str, Any], state_dim: int, image_key: str | None) -> tuple[list[str], list[int], str]:
    """Obs keys of the state (split back as imported) and of the image."""
    source = meta.get("hdf5") if isinstance(meta.get("hdf5"), dict) else {}
    keys, dims = source.get("state_keys"), source.get("state_dims")
    if not (isinstance(keys, list) and isinstance(dims, list) and len(keys) == len(dims) and keys
            and sum(dims) == state_dim):
        keys, dims = [DEFAULT_STATE_KEY], [state_dim]
    image_key = image_key or source.get("image_key") or DEFAULT_IMAGE_KEY
    if image_key in keys or image_key == FLOW_OBS_KEY:
        raise HDF5DataError(f"image key {image_key!r} collides with a state obs key {keys + [FLOW_OBS_KEY]}")
    return list(keys), [int(d) for d in dims], image_key


def export_hdf5(
    demo_folder: str | os.PathLike,
    path: str | os.PathLike,
    *,
    image_key: str | None = None,
    store_flow: bool | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write a demo folder as a robomimic-format HDF5 file (see the module docstring).

    Per demo: ``actions`` (the stored actions), ``obs/<state key(s)>`` (the state, split back into
    the keys it was imported from, else one key ``state``), ``obs/<image_key>`` (uint8
    ``[T, H, W, 3]``), ``rewards`` (float32: 1 on the last step of an episode the folder says
    succeeded, 0 elsewhere; all zeros when the folder does not say: only folders made by
    :func:`~ppl_rl.data.collect.collect_demos`, which keeps successful episodes only, or imported
    from a file with rewards do), ``dones`` (uint8: 1 on the last step, as in LIBERO's files),
    ``states`` (the stored state), attr ``num_samples``; and the ``ppl_*`` entries that make the
    import of the export lossless. ``data`` gets ``total``, ``num_demos``, ``env_args`` (the
    imported file's, or ``env_name``/``env_kwargs`` from the meta; plus the ``ppl_rl`` record) and
    ``problem_info`` (with the instruction as ``language_instruction``). Demos keep the names they
    were imported under (else ``demo_<i>``); a folder imported through a filter key gets
    ``mask/<filter_key>`` naming all of them.

    The file is written to a temporary file beside ``path`` and moved into place at the end.

    Args:
        demo_folder: a skill folder (``<root>/<suite>/<skill>``).
        path: the HDF5 file to write.
        image_key: obs key of the image. Default: the key the folder was imported from, else
            ``"agentview_rgb"`` (LIBERO's).
        store_flow: write ``obs/ppl_flow``: ``None`` (default) for the demos whose stored flow
            recomputation would not give back bit for bit; ``True`` for every demo; ``False`` never.
        overwrite: replace an existing file. Default False (refuse).
        progress: show a progress bar over the demos.

    Returns:
        The path written.

    Raises:
        HDF5DataError: the folder is missing, incomplete or damaged, or ``path`` exists and
            ``overwrite`` is False, or is a folder.
        ImportError: h5py is not installed (``pip install ppl_rl[hdf5]``).

    Example:
        >>> export_hdf5("runs/demos/tabletop/grasp_cube", "grasp_cube.hdf5")  # doctest: +SKIP
        PosixPath('grasp_cube.hdf5')
    """
    h5py = _h5py()
    path = Path(path)
    try:
        data, meta = open_demo_folder(demo_folder)
    except DemoDatasetError as err:
        raise HDF5DataError((str(err).splitlines() or ["unreadable demo folder"])[0]) from None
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
        raise HDF5DataError(f"{str(demo_folder)!r}: episode_lengths of meta.json do not add up to n_steps")
    state_dim = int(data[STATE].shape[-1])
    state_keys, state_dims, image_key = _layout(meta, state_dim, image_key)
    success = _episode_success(meta)
    source = meta.get("hdf5") if isinstance(meta.get("hdf5"), dict) else {}
    names = source.get("demos")
    if not (isinstance(names, list) and len(names) == len(lengths) and len(set(names)) == len(names)
            and all(isinstance(n, str) and _DEMO_NAME.match(n) for n in names)):
        names = [f"demo_{i}" for i in range(len(lengths))]
    backend = meta.get("env", {}).get("flow_backend")
    has_expert = EXPERT_ACTION in data.keys(True, True)
    descriptive = {k: v for k, v in meta.items() if k not in _WRITER_FIELDS}
    env_args = copy.deepcopy(source.get("env_args")) if isinstance(source.get("env_args"), dict) else {
        "env_name": meta.get("skill", ""), "env_kwargs": meta.get("env", {})}
    env_args[PPL_RECORD_KEY] = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "meta": descriptive,
                                "state_keys": state_keys, "state_dims": state_dims, "image_key": image_key}
    problem_info = source.get("problem_info")
    problem_info = copy.deepcopy(problem_info) if isinstance(problem_info, dict) else {}
    if meta.get("instruction"):
        problem_info["language_instruction"] = meta["instruction"]

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            grp = f.create_group("data")
            start = 0
            for i, (name, t) in enumerate(tqdm(list(zip(names, lengths)), desc=path.name, unit="demo",
                                               disable=not progress, leave=False)):
                rows = slice(start, start + t)
                start += t
                demo = grp.create_group(name)
                state = np.ascontiguousarray(data[STATE][rows].numpy())
                images = data[IMAGE][rows].contiguous()
                obs = demo.create_group("obs")
                col = 0
                for key, d in zip(state_keys, state_dims):
                    obs.create_dataset(key, data=state[:, col:col + d])
                    col += d
                obs.create_dataset(image_key, data=np.ascontiguousarray(images.permute(0, 2, 3, 1).numpy()))
                flow = data[FLOW][rows].contiguous()
                keep = store_flow
                if keep is None:
                    keep = backend not in IMPORT_FLOW_BACKENDS or not torch.equal(
                        flow_of_episode(images, backend).to(flow.dtype), flow)
                if keep:
                    obs.create_dataset(FLOW_OBS_KEY, data=flow.numpy())
                demo.create_dataset("actions", data=data[ACTION][rows].numpy())
                rewards = np.zeros(t, dtype=np.float32)
                if success is not None and success[i]:
                    rewards[-1] = 1.0
                dones = np.zeros(t, dtype=np.uint8)
                dones[-1] = 1
                demo.create_dataset("rewards", data=rewards)
                demo.create_dataset("dones", data=dones)
                demo.create_dataset("states", data=state)
                demo.create_dataset(SKILL_ID_KEY, data=data[SKILL_ID][rows].numpy().astype(np.int64))
                if has_expert:
                    demo.create_dataset(EXPERT_ACTION_KEY, data=data[EXPERT_ACTION][rows].numpy())
                demo.attrs["num_samples"] = t
            grp.attrs["total"] = int(sum(lengths))
            grp.attrs["num_demos"] = len(lengths)
            grp.attrs["env_args"] = json.dumps(env_args)
            grp.attrs["problem_info"] = json.dumps(problem_info)
            filter_key = source.get("filter_key")
            if isinstance(filter_key, str) and filter_key:
                f.create_dataset(f"mask/{filter_key}", data=np.array(names, dtype="S"))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
