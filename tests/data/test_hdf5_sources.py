"""HDF5 files as users bring them: every layout round-trips, low-dim files import state-only, damaged
files and NaN are one line that leaves nothing behind.

The files are written here with h5py in the layouts of robomimic (``low_dim.hdf5`` and image
files: ``docs/datasets/overview.md``), LIBERO (``scripts/create_dataset.py``) and MimicGen (robomimic's
layout plus ``datagen_info``, ``src_demo_inds``, ``src_demo_labels``), with the dtypes those files
hold (float64 actions and low-dim obs, int64 dones, byte-string masks, gzip chunks).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from test_hdf5 import LIBERO_STATE, ROBOMIMIC_STATE, _assert_same_folder, _frames, write_libero, write_robomimic

from ppl_rl.data.dataset import DemoDataset, MultiSkillDataset
from ppl_rl.data.hdf5 import KEPT_FILE, HDF5DataError, export_hdf5, import_hdf5
from ppl_rl.data.storage import DemoDatasetError, open_demo_folder, skill_dir
from ppl_rl.keys import ACTION, FLOW, IMAGE, STATE, STATE_HISTORY

ROOT = Path(__file__).resolve().parents[2]
#: robomimic's low-dim obs keys of a single-arm task (Lift, Can, Square: ``low_dim_v15.hdf5``).
LOW_DIM_OBS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_eef_vel_ang": 3,
               "robot0_eef_vel_lin": 3, "robot0_gripper_qpos": 2, "robot0_gripper_qvel": 2,
               "robot0_joint_pos": 7, "robot0_joint_pos_cos": 7, "robot0_joint_pos_sin": 7,
               "robot0_joint_vel": 7}
LOW_DIM_STATE = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]
LOW_DIM_LENGTHS = (9, 12, 7, 10)


def write_robomimic_low_dim(path: Path, lengths=LOW_DIM_LENGTHS, seed: int = 3) -> None:
    """robomimic's ``low_dim.hdf5``: no camera, obs and next_obs, float64 everywhere, int64 dones,
    ``model_file`` per demo, the masks robomimic ships (``20_percent``, ``train``, ``valid``, ...)."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {
            "has_renderer": False, "has_offscreen_renderer": False, "use_camera_obs": False,
            "control_freq": 20, "robots": "Panda", "controller_configs": {"type": "OSC_POSE"}}})
        for i, t in enumerate(lengths):
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = np.int64(t)
            demo.attrs["model_file"] = f"<mujoco model='demo_{i}'><worldbody/></mujoco>"
            demo.create_dataset("actions", data=rng.uniform(-1, 1, (t, 7)))
            demo.create_dataset("states", data=rng.normal(size=(t, 32)))
            rewards = np.zeros(t)
            rewards[-1] = 1.0
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=(rewards > 0).astype(np.int64))
            for group in ("obs", "next_obs"):
                g = demo.create_group(group)
                for key, d in LOW_DIM_OBS.items():
                    g.create_dataset(key, data=rng.normal(size=(t, d)))
        data.attrs["total"] = np.int64(sum(lengths))
        names = [f"demo_{i}" for i in range(len(lengths))]
        masks = {"train": names[:3], "valid": names[3:], "20_percent": names[:1], "20_percent_train": names[:1],
                 "20_percent_valid": names[3:], "50_percent": names[:2]}
        for key, chosen in masks.items():
            f[f"mask/{key}"] = np.array(chosen, dtype="S")


def write_mimicgen(path: Path, lengths=(8, 11), seed: int = 4) -> None:
    """A MimicGen-generated file: robomimic's layout (images, gzip chunks) plus ``datagen_info``
    (nested groups), ``src_demo_inds``/``src_demo_labels`` and the generation attributes."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Coffee_D0", "type": 1, "env_kwargs": {"robots": "Panda"}})
        for i, t in enumerate(lengths):
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = t
            demo.attrs["model_file"] = "<mujoco model='coffee'/>"
            demo.attrs["src_demo_inds"] = np.array([i, i + 1])
            demo.create_dataset("actions", data=rng.uniform(-1, 1, (t, 7)), chunks=(4, 7), compression="gzip")
            demo.create_dataset("states", data=rng.normal(size=(t, 40)), compression="gzip")
            demo.create_dataset("rewards", data=np.zeros(t))
            demo.create_dataset("dones", data=np.zeros(t, dtype=np.int64))
            demo.create_dataset("src_demo_inds", data=np.array([i]))
            demo.create_dataset("src_demo_labels", data=np.full((t, 1), i))
            obs = demo.create_group("obs")
            obs.create_dataset("agentview_image", data=_frames(rng, t, 24), chunks=(1, 24, 24, 3), compression="gzip")
            obs.create_dataset("robot0_eef_pos", data=rng.normal(size=(t, 3)).astype(np.float32))
            obs.create_dataset("robot0_gripper_qpos", data=rng.normal(size=(t, 2)))
            obs.create_dataset("object", data=rng.normal(size=(t, 14)))
            info = demo.create_group("datagen_info")
            info.create_dataset("eef_pose", data=rng.normal(size=(t, 4, 4)))
            info.create_dataset("target_pose", data=rng.normal(size=(t, 4, 4)))
            info.create_dataset("gripper_action", data=rng.normal(size=(t, 1)))
            for obj in ("coffee_machine", "coffee_pod"):
                info.create_dataset(f"object_poses/{obj}", data=rng.normal(size=(t, 4, 4)))
            info.create_dataset("subtask_term_signals/grasp", data=(np.arange(t) > t // 2).astype(np.int64))
        data.attrs["total"] = sum(lengths)
        f["mask/train"] = np.array([f"demo_{i}" for i in range(len(lengths))], dtype="S")


LAYOUTS = {
    "robomimic": (write_robomimic, {"state_keys": ROBOMIMIC_STATE, "image_key": "agentview_image",
                                    "instruction": "lift the cube"}),
    "robomimic_low_dim": (write_robomimic_low_dim, {"state_keys": LOW_DIM_STATE, "instruction": "lift the cube"}),
    "libero": (write_libero, {"state_keys": LIBERO_STATE, "image_key": "agentview_rgb"}),
    "mimicgen": (write_mimicgen, {"state_keys": ["robot0_eef_pos", "robot0_gripper_qpos", "object"],
                                  "image_key": "agentview_image", "instruction": "make coffee"}),
}


def _contents(f) -> tuple[dict[str, tuple], dict[str, np.ndarray]]:
    """Every attribute (``path@name``: dtype, shape, value) and dataset (path: array) of an open file."""
    attrs, datasets = {}, {}

    def add_attrs(path, obj):
        for name in obj.attrs:
            aid = obj.attrs.get_id(name)
            attrs[f"{path}@{name}"] = (aid.dtype, aid.shape, obj.attrs[name])

    add_attrs("/", f)

    def visit(path, obj):
        add_attrs(path, obj)
        if isinstance(obj, h5py.Dataset):
            datasets[path] = obj[()]

    f.visititems(visit)
    return attrs, datasets


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def _assert_file_keeps(source: Path, exported: Path) -> None:
    """``exported`` holds every dataset and attribute of ``source``, dtype, shape and value."""
    with h5py.File(source, "r") as s, h5py.File(exported, "r") as e:
        (src_attrs, src_data), (out_attrs, out_data) = _contents(s), _contents(e)
    for key, (dtype, shape, value) in src_attrs.items():
        assert key in out_attrs, f"attribute {key} lost"
        got_dtype, got_shape, got = out_attrs[key]
        assert (got_dtype, got_shape) == (dtype, shape), key
        assert _equal(got, value), key
    for key, value in src_data.items():
        assert key in out_data, f"dataset {key} lost"
        assert _equal(out_data[key], value), f"{key}: {out_data[key].dtype} {out_data[key].shape} vs " \
                                             f"{value.dtype} {value.shape}"
    # What the export adds is its own: ppl_* entries only.
    extra = [k for k in [*out_attrs, *out_data] if k not in src_attrs and k not in src_data]
    assert all("ppl_" in k.rsplit("/", 1)[-1] or k.endswith("@ppl_rl") for k in extra), extra


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_file_to_folder_to_file_keeps_every_dataset_and_attribute(tmp_path, layout):
    write, kwargs = LAYOUTS[layout]
    write(tmp_path / "source.hdf5")
    import_hdf5(tmp_path / "source.hdf5", tmp_path / "demos", "s", "k", progress=False, **kwargs)
    folder = skill_dir(tmp_path / "demos", "s", "k")
    assert (folder / KEPT_FILE).is_file()
    export_hdf5(folder, tmp_path / "out.hdf5", progress=False)
    _assert_file_keeps(tmp_path / "source.hdf5", tmp_path / "out.hdf5")
    # And the export imports back to the very folder (arrays and meta, the kept file's digest included).
    import_hdf5(tmp_path / "out.hdf5", tmp_path / "again", "s", "k", progress=False)
    _assert_same_folder(folder, skill_dir(tmp_path / "again", "s", "k"))
    assert (skill_dir(tmp_path / "again", "s", "k") / KEPT_FILE).read_bytes() == (folder / KEPT_FILE).read_bytes()


def test_export_takes_the_source_file_for_a_folder_that_kept_none(tmp_path):
    write_mimicgen(tmp_path / "mg.hdf5")
    kwargs = LAYOUTS["mimicgen"][1]
    import_hdf5(tmp_path / "mg.hdf5", tmp_path / "demos", "s", "k", keep_source=False, progress=False, **kwargs)
    folder = skill_dir(tmp_path / "demos", "s", "k")
    assert not (folder / KEPT_FILE).exists()
    export_hdf5(folder, tmp_path / "out.hdf5", source=tmp_path / "mg.hdf5", progress=False)
    _assert_file_keeps(tmp_path / "mg.hdf5", tmp_path / "out.hdf5")
    write_mimicgen(tmp_path / "other.hdf5", seed=9)  # same layout, other values: not this folder's file
    with pytest.raises(HDF5DataError, match=r"data/demo_0/actions differs from the folder's actions"):
        export_hdf5(folder, tmp_path / "x.hdf5", source=tmp_path / "other.hdf5", progress=False)
    assert not (tmp_path / "x.hdf5").exists()


def test_filtered_import_exports_its_demos_with_every_mask_restricted(tmp_path):
    write_robomimic_low_dim(tmp_path / "low_dim.hdf5")
    import_hdf5(tmp_path / "low_dim.hdf5", tmp_path / "demos", "robomimic", "lift", filter_key="train",
                progress=False, **LAYOUTS["robomimic_low_dim"][1])
    out = export_hdf5(skill_dir(tmp_path / "demos", "robomimic", "lift"), tmp_path / "out.hdf5", progress=False)
    with h5py.File(out, "r") as f, h5py.File(tmp_path / "low_dim.hdf5", "r") as src:
        assert sorted(f["data"].keys()) == ["demo_0", "demo_1", "demo_2"]
        assert sorted(f["mask"].keys()) == sorted(src["mask"].keys())  # every mask, not only the filter's
        assert [n.decode() for n in f["mask/50_percent"][()]] == ["demo_0", "demo_1"]
        assert f["mask/valid"].shape == (0,)  # demo_3 was not imported
        assert f["data"].attrs["total"] == sum(LOW_DIM_LENGTHS[:3])
        assert f["data"].attrs["total"].dtype == np.int64
        for name in ("demo_0", "demo_1", "demo_2"):
            for key in ("states", "rewards", "dones", "actions", "obs/robot0_joint_vel", "next_obs/object"):
                assert _equal(f["data"][name][key][()], src["data"][name][key][()]), (name, key)
            assert f["data"][name].attrs["model_file"] == src["data"][name].attrs["model_file"]


# ----------------------------------------------------------------------------- low-dim files
def test_robomimic_low_dim_file_imports_state_only_and_trains_a_state_policy(tmp_path):
    write_robomimic_low_dim(tmp_path / "low_dim.hdf5")
    meta = import_hdf5(tmp_path / "low_dim.hdf5", tmp_path / "demos", "robomimic", "lift", progress=False,
                       **LAYOUTS["robomimic_low_dim"][1])
    folder = skill_dir(tmp_path / "demos", "robomimic", "lift")
    data, _ = open_demo_folder(folder)
    assert IMAGE not in data.keys(True, True) and FLOW not in data.keys(True, True)
    assert data[STATE].shape == (sum(LOW_DIM_LENGTHS), 3 + 4 + 2 + 10) and data[ACTION].shape[-1] == 7
    assert meta["env"]["image_size"] is None and meta["hdf5"]["image_key"] is None
    assert "text-only query (method=ppl_text)" in meta["flow_source"]
    assert meta["episode_success"] == [True] * 4
    # A state policy's windows; a policy reading the flow or images is refused with one line.
    ds = DemoDataset(tmp_path / "demos", "lift", suite="robomimic", n_obs_steps=2, horizon=4, seed=0,
                     with_flow=False)
    batch = ds.sample(8)
    assert batch[STATE_HISTORY].shape == (8, 2, 19) and batch[ACTION].shape == (8, 4, 7)
    assert ds.image_size is None and torch.isfinite(ds.stats()[STATE]["std"]).all()
    assert MultiSkillDataset.from_datasets([ds, ds], seed=0).sample(4)[ACTION].shape == (4, 4, 7)
    with pytest.raises(DemoDatasetError, match="state-only .* the flow were asked for") as err:
        DemoDataset(tmp_path / "demos", "lift", suite="robomimic", with_flow=True)
    assert "\n" not in str(err.value)


# ----------------------------------------------------------------------------- damaged files, NaN
def _corrupt_chunk(path: Path, dataset: str, chunk: int = 1) -> None:
    """Flips bytes inside one compressed chunk of ``dataset``."""
    with h5py.File(path, "r") as f:
        offset = f[dataset].id.get_chunk_info(chunk).byte_offset
    raw = bytearray(path.read_bytes())
    for k in range(offset, offset + 32):
        raw[k] ^= 0xA5
    path.write_bytes(bytes(raw))


def _compressed(path: Path, dataset: str) -> None:
    with h5py.File(path, "a") as f:
        values = f[dataset][()]
        del f[dataset]
        f.create_dataset(dataset, data=values, chunks=(2, *values.shape[1:]), compression="gzip")


def _import_refused(tmp_path, path, match, **kwargs) -> str:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    kwargs = {"state_keys": LIBERO_STATE, "image_key": "agentview_rgb", **kwargs}
    with pytest.raises(HDF5DataError) as err:
        import_hdf5(path, out, "libero_goal", "s", progress=False, **kwargs)
    line = str(err.value)
    assert "\n" not in line, line
    assert re.search(match, line), line
    assert list(out.iterdir()) == []  # nothing under --out, not even the suite folder
    return line


def test_truncated_file_is_one_line(tmp_path):
    path = tmp_path / "l.hdf5"
    write_libero(path)
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)
    assert h5py.is_hdf5(str(path))  # the header is intact: is_hdf5 alone does not see it
    _import_refused(tmp_path, path, r"'.*l\.hdf5' cannot be opened as HDF5 \(.*truncated file.*\); the file is "
                                    r"truncated or damaged")


@pytest.mark.parametrize("dataset", ["data/demo_1/obs/agentview_rgb", "data/demo_2/actions"])
def test_damaged_chunk_names_the_dataset_and_leaves_nothing(tmp_path, dataset):
    # Images are read while the folder is written, actions while planning: both leave nothing.
    path = tmp_path / "l.hdf5"
    write_libero(path)
    _compressed(path, dataset)
    _corrupt_chunk(path, dataset)
    _import_refused(tmp_path, path, rf"'.*l\.hdf5': cannot read {dataset} \(.*\); the file is truncated or damaged")


def test_damaged_chunk_keeps_the_folder_that_was_there(tmp_path):
    path = tmp_path / "l.hdf5"
    write_libero(path)
    meta = import_hdf5(path, tmp_path / "out", "libero_goal", "s", state_keys=LIBERO_STATE,
                       image_key="agentview_rgb", progress=False)
    _compressed(path, "data/demo_1/obs/agentview_rgb")
    _corrupt_chunk(path, "data/demo_1/obs/agentview_rgb")
    with pytest.raises(HDF5DataError, match="cannot read data/demo_1/obs/agentview_rgb"):
        import_hdf5(path, tmp_path / "out", "libero_goal", "s", state_keys=LIBERO_STATE, image_key="agentview_rgb",
                    overwrite=True, progress=False)
    folder = skill_dir(tmp_path / "out", "libero_goal", "s")
    assert open_demo_folder(folder)[1]["checksum"] == meta["checksum"]
    assert sorted(p.name for p in folder.parent.iterdir()) == ["s"]  # no temporary folder left


@pytest.mark.parametrize("where,key", [("actions", "actions"), ("obs", "gripper_states")])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_values_are_refused_naming_demo_key_and_step(tmp_path, where, key, bad):
    path = tmp_path / "l.hdf5"
    write_libero(path)
    dataset = f"data/demo_2/{key}" if where == "actions" else f"data/demo_2/obs/{key}"
    with h5py.File(path, "a") as f:
        values = f[dataset][()]
        values[4, 1] = bad
        values[7, 0] = bad
        f[dataset][...] = values
    _import_refused(tmp_path, path, rf"'.*l\.hdf5': {dataset} holds 2 non-finite values, the first \({bad}\) at "
                                    rf"step 4, column 1; .*\(--allow-nonfinite\)")
    meta = import_hdf5(path, tmp_path / "kept", "libero_goal", "s", state_keys=LIBERO_STATE,
                       image_key="agentview_rgb", allow_nonfinite=True, progress=False)
    assert meta["nonfinite"] == [{"demo": "demo_2", "dataset": dataset, "count": 2, "first_step": 4}]


def test_obs_key_that_is_a_group_is_named_as_a_group(tmp_path):
    path = tmp_path / "l.hdf5"
    write_libero(path)
    with h5py.File(path, "a") as f:
        for name in f["data"]:
            values = f[f"data/{name}/obs/joint_states"][()]
            del f[f"data/{name}/obs/joint_states"]
            f[f"data/{name}/obs/joint_states/pos"] = values
    _import_refused(tmp_path, path, r"data/demo_0/obs/joint_states is a group, not a dataset \(its members: "
                                    r"\['pos'\]\)")


# ----------------------------------------------------------------------------- the recipe, as a user runs it
def _recipe(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="egl")
    env.pop("PPL_DEBUG", None)
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "import_hdf5.py"), *args, "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=300)


def test_import_recipe_output_and_damaged_file_exit_status(tmp_path):
    write_robomimic_low_dim(tmp_path / "low_dim.hdf5")
    done = _recipe(str(tmp_path / "low_dim.hdf5"), "--suite", "robomimic", "--skill", "lift", "--state-keys",
                   ",".join(LOW_DIM_STATE), "--instruction", "lift the cube", "--out", str(tmp_path / "demos"))
    assert done.returncode == 0, done.stderr
    # One line on stdout, the result: no TorchRL INFO line before it; it says the folder is state-only.
    assert done.stdout.count("\n") == 1 and done.stdout.startswith("imported 4 demos (38 steps)"), done.stdout
    assert "state-only, flow of the prompt query: none" in done.stdout and "method=ppl_text" in done.stdout
    with open(tmp_path / "low_dim.hdf5", "r+b") as f:
        f.truncate((tmp_path / "low_dim.hdf5").stat().st_size // 2)
    done = _recipe(str(tmp_path / "low_dim.hdf5"), "--suite", "robomimic", "--skill", "lift", "--state-keys",
                   "object", "--instruction", "x", "--out", str(tmp_path / "fresh"))
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and done.stderr.startswith("error: ") and "Traceback" not in done.stderr
    assert "low_dim.hdf5' cannot be opened as HDF5" in done.stderr
    assert not (tmp_path / "fresh").exists()
