"""robomimic-format HDF5: import of LIBERO's and robomimic's layouts, export, lossless round trip, errors.

The files are written here with h5py in each project's layout (LIBERO: ``scripts/create_dataset.py``;
robomimic: ``docs/datasets/overview.md`` and ``file_utils.create_hdf5_filter_key``), small enough
that the whole file runs in a few seconds.
"""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import cv2
import h5py  # a hard import: without h5py these tests fail, they do not skip
import numpy as np
import pytest
import torch
from demo_synth import SUITE, write_skill
from tensordict import TensorDict

from ppl_rl.cli import run_cli
from ppl_rl.config import ConfigError
from ppl_rl.data.collect import flow_of_episode
from ppl_rl.data.hdf5 import FLOW_OBS_KEY, HDF5DataError, export_hdf5, import_hdf5
from ppl_rl.data.storage import DemoWriter, open_demo_folder, skill_dir
from ppl_rl.keys import ACTION, EPISODE, EXPERT_ACTION, FLOW, IMAGE, SKILL_ID, STATE, STEP

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
SIZE = 32
LENGTHS = (12, 10, 11)
LIBERO_INSTRUCTION = "put the black bowl on the plate"
LIBERO_STATE = ["ee_pos", "gripper_states", "joint_states"]
ROBOMIMIC_STATE = ["robot0_eef_pos", "robot0_gripper_qpos", "object"]
#: robomimic orders demos by their number: demo_10 after demo_2, unlike a string sort.
ROBOMIMIC_DEMOS = ("demo_0", "demo_2", "demo_10")


def _frames(rng: np.random.Generator, t: int, size: int = SIZE) -> np.ndarray:
    """uint8 [t, size, size, 3]: a random texture moving one pixel right and down per step."""
    texture = rng.integers(0, 256, (size + t, size + t, 3), dtype=np.uint8)
    return np.stack([texture[t - i:t - i + size, t - i:t - i + size] for i in range(t)])


def write_libero(path: Path, lengths=LENGTHS, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """A file in LIBERO's layout; returns ``{demo: {dataset: array}}``."""
    rng = np.random.default_rng(seed)
    arrays = {}
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        grp.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                "domain_name": "robosuite",
                                                "language_instruction": LIBERO_INSTRUCTION})
        grp.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                            "problem_name": "libero_tabletop_manipulation",
                                            "bddl_file": "put_the_black_bowl_on_the_plate.bddl",
                                            "env_kwargs": {"control_freq": 20, "camera_heights": SIZE}})
        grp.attrs["macros_image_convention"] = "opengl"
        grp.attrs["bddl_file_name"] = "put_the_black_bowl_on_the_plate.bddl"
        for i, t in enumerate(lengths):
            d = {
                "agentview_rgb": _frames(rng, t), "eye_in_hand_rgb": _frames(rng, t),
                "ee_pos": rng.normal(size=(t, 3)), "ee_ori": rng.normal(size=(t, 3)),
                "gripper_states": rng.normal(size=(t, 2)), "joint_states": rng.normal(size=(t, 7)),
                "actions": rng.uniform(-1, 1, size=(t, 7)), "states": rng.normal(size=(t, 20)),
            }
            d["ee_states"] = np.concatenate([d["ee_pos"], d["ee_ori"]], 1)
            demo = grp.create_group(f"demo_{i}")
            obs = demo.create_group("obs")
            for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "ee_states", "gripper_states",
                      "joint_states"):
                obs.create_dataset(k, data=d[k])
            rewards = np.zeros(t, dtype=np.uint8)
            rewards[-1] = 1
            demo.create_dataset("actions", data=d["actions"])
            demo.create_dataset("states", data=d["states"])
            demo.create_dataset("robot_states", data=rng.normal(size=(t, 9)))
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=rewards.copy())
            demo.attrs["num_samples"] = t
            demo.attrs["model_file"] = "<mujoco/>"
            demo.attrs["init_state"] = d["states"][0]
            arrays[f"demo_{i}"] = d
        grp.attrs["num_demos"] = len(lengths)
        grp.attrs["total"] = sum(lengths)
    return arrays


def write_robomimic(path: Path, lengths=LENGTHS, seed: int = 1) -> dict[str, dict[str, np.ndarray]]:
    """A file in robomimic's layout (next_obs, env_args, mask/train and mask/valid, no problem_info)."""
    rng = np.random.default_rng(seed)
    arrays = {}
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1,
                                            "env_kwargs": {"robots": ["Panda"], "control_freq": 20}})
        for name, t in zip(ROBOMIMIC_DEMOS, lengths):
            d = {"agentview_image": _frames(rng, t), "robot0_eef_pos": rng.normal(size=(t, 3)),
                 "robot0_gripper_qpos": rng.normal(size=(t, 2)), "object": rng.normal(size=(t, 10)),
                 "actions": rng.uniform(-1, 1, size=(t, 7))}
            demo = grp.create_group(name)
            for group in ("obs", "next_obs"):
                g = demo.create_group(group)
                for k in ("agentview_image", *ROBOMIMIC_STATE):
                    g.create_dataset(k, data=d[k])
            rewards = np.zeros(t)
            rewards[-2:] = 1.0
            demo.create_dataset("actions", data=d["actions"])
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=(rewards > 0).astype(np.int64))
            demo.create_dataset("states", data=rng.normal(size=(t, 32)))
            demo.attrs["num_samples"] = t
            arrays[name] = d
        grp.attrs["total"] = sum(lengths)
        f["mask/train"] = np.array(["demo_10", "demo_0"], dtype="S")
        f["mask/valid"] = np.array(["demo_2"], dtype="S")
    return arrays


def _stored(root: Path, suite: str, skill: str):
    data, meta = open_demo_folder(skill_dir(root, suite, skill))
    return data.clone(), meta


def _check_against_file(data, arrays, demos, state_keys, image_key):
    """The stored tensors are the file's: state concatenated in order, images channels-first."""
    state = np.concatenate([np.concatenate([arrays[n][k].reshape(len(arrays[n][k]), -1) for k in state_keys], 1)
                            for n in demos]).astype(np.float32)
    assert torch.equal(data[STATE], torch.from_numpy(state))
    action = np.concatenate([arrays[n]["actions"] for n in demos]).astype(np.float32)
    assert torch.equal(data[ACTION], torch.from_numpy(action))
    images = np.concatenate([arrays[n][image_key] for n in demos]).transpose(0, 3, 1, 2)
    assert torch.equal(data[IMAGE], torch.from_numpy(np.ascontiguousarray(images)))
    lengths = [len(arrays[n]["actions"]) for n in demos]
    assert data[EPISODE].tolist() == [i for i, t in enumerate(lengths) for _ in range(t)]
    assert data[STEP].tolist() == [s for t in lengths for s in range(t)]
    # The flow is collection's: flow_of_episode on each episode's images, stored as float16.
    start = 0
    for t in lengths:
        expected = flow_of_episode(data[IMAGE][start:start + t].contiguous()).to(torch.float16)
        assert torch.equal(data[FLOW][start:start + t], expected)
        start += t
    assert data[FLOW].abs().max() > 0.5  # the texture moves: a real flow, not zeros


# ----------------------------------------------------------------------------- import
def test_import_libero_layout(tmp_path):
    arrays = write_libero(tmp_path / "libero.hdf5")
    meta = import_hdf5(tmp_path / "libero.hdf5", tmp_path / "demos", "libero_goal", "bowl_on_plate",
                       state_keys=LIBERO_STATE, image_key="agentview_rgb", progress=False)
    data, stored_meta = _stored(tmp_path / "demos", "libero_goal", "bowl_on_plate")
    assert stored_meta == meta
    _check_against_file(data, arrays, ["demo_0", "demo_1", "demo_2"], LIBERO_STATE, "agentview_rgb")
    assert data[STATE].shape == (sum(LENGTHS), 3 + 2 + 7)
    assert meta["instruction"] == LIBERO_INSTRUCTION  # problem_info.language_instruction
    assert meta["episode_lengths"] == list(LENGTHS) and meta["episode_success"] == [True] * 3
    assert meta["skill_index"] == 0 and data[SKILL_ID].unique().tolist() == [0]  # not a registered suite
    assert meta["env"] == {"image_size": SIZE, "state_dim": 12, "action_dim": 7, "flow_backend": "dis",
                           "flow_dtype": "float16"}
    assert meta["hdf5"]["state_dims"] == [3, 2, 7] and meta["hdf5"]["demos"] == ["demo_0", "demo_1", "demo_2"]
    assert meta["hdf5"]["env_args"]["env_kwargs"]["control_freq"] == 20
    assert EXPERT_ACTION not in data


def test_import_robomimic_layout_filter_keys_and_instruction(tmp_path):
    arrays = write_robomimic(tmp_path / "lift.hdf5")
    for key, demos in (("train", ["demo_0", "demo_10"]), ("valid", ["demo_2"]), (None, list(ROBOMIMIC_DEMOS))):
        skill = f"lift_{key}"
        meta = import_hdf5(tmp_path / "lift.hdf5", tmp_path / "demos", "robomimic", skill,
                           state_keys=ROBOMIMIC_STATE, image_key="agentview_image", instruction="lift the cube",
                           filter_key=key, progress=False)
        data, _ = _stored(tmp_path / "demos", "robomimic", skill)
        _check_against_file(data, arrays, demos, ROBOMIMIC_STATE, "agentview_image")
        assert meta["hdf5"]["demos"] == demos and meta["hdf5"]["filter_key"] == key
        assert meta["instruction"] == "lift the cube"
        assert meta["episode_success"] == [True] * len(demos)


def test_instruction_argument_wins_and_registered_suite_gives_the_skill_index(tmp_path):
    write_libero(tmp_path / "libero.hdf5", lengths=(5,))
    meta = import_hdf5(tmp_path / "libero.hdf5", tmp_path / "demos", "tabletop", "close_drawer",
                       state_keys=["ee_pos"], image_key="agentview_rgb", instruction="close it", progress=False)
    data, _ = _stored(tmp_path / "demos", "tabletop", "close_drawer")
    assert meta["instruction"] == "close it"
    assert meta["skill_index"] == 6 and data[SKILL_ID].tolist() == [6] * 5  # tabletop's close_drawer


def test_images_are_resized_to_the_image_size(tmp_path):
    arrays = write_libero(tmp_path / "libero.hdf5", lengths=(6, 4))
    meta = import_hdf5(tmp_path / "libero.hdf5", tmp_path / "demos", "libero_goal", "s", state_keys=["ee_pos"],
                       image_key="eye_in_hand_rgb", image_size=16, progress=False)
    data, _ = _stored(tmp_path / "demos", "libero_goal", "s")
    frames = np.concatenate([arrays[n]["eye_in_hand_rgb"] for n in ("demo_0", "demo_1")])
    expected = np.stack([cv2.resize(x, (16, 16), interpolation=cv2.INTER_AREA) for x in frames])
    assert torch.equal(data[IMAGE], torch.from_numpy(np.ascontiguousarray(expected.transpose(0, 3, 1, 2))))
    assert data[FLOW].shape == (10, 2, 16, 16)
    assert torch.equal(data[FLOW][6:], flow_of_episode(data[IMAGE][6:].contiguous()).half())
    assert meta["env"]["image_size"] == 16 and meta["hdf5"]["image_shape"] == [SIZE, SIZE]


# ----------------------------------------------------------------------------- export
def _collected_like(root: Path) -> Path:
    """A folder as collect_demos writes it: expert actions, skill id 3, all episodes successful."""
    rng = torch.Generator().manual_seed(0)
    path = skill_dir(root, SUITE, "press_button")
    with DemoWriter(path, capacity=40) as w:
        for t in (9, 7):
            images = torch.randint(0, 256, (t, 3, 24, 24), generator=rng, dtype=torch.uint8)
            action = torch.randn(t, 4, generator=rng)
            w.add_episode(TensorDict({
                STATE: torch.randn(t, 6, generator=rng), IMAGE: images, FLOW: flow_of_episode(images),
                ACTION: action, EXPERT_ACTION: action + 0.5, SKILL_ID: torch.full((t, 1), 3),
            }, [t]))
        w.finalize({"suite": SUITE, "skill": "press_button", "skill_index": 3, "instruction": "press the button",
                    "env": {"image_size": 24, "flow_backend": "dis", "flow_dtype": "float16"},
                    "attempts": 3, "expert_success_rate": 2 / 3, "episode_seeds": [11, 12]})
    return path


def _assert_same_folder(a: Path, b: Path) -> None:
    data_a, meta_a = open_demo_folder(a)
    data_b, meta_b = open_demo_folder(b)
    assert meta_b == meta_a  # every field, the checksum of the arrays included
    assert sorted(map(str, data_b.keys(True, True))) == sorted(map(str, data_a.keys(True, True)))
    for key in data_a.keys(True, True):
        assert data_b[key].dtype == data_a[key].dtype and torch.equal(data_b[key], data_a[key]), key


@pytest.mark.parametrize("kind", ["libero", "collected", "synthetic"])
def test_export_then_import_is_lossless(tmp_path, kind):
    if kind == "libero":
        write_libero(tmp_path / "libero.hdf5")
        import_hdf5(tmp_path / "libero.hdf5", tmp_path / "a", "libero_goal", "s", state_keys=LIBERO_STATE,
                    image_key="agentview_rgb", filter_key=None, progress=False)
        folder = skill_dir(tmp_path / "a", "libero_goal", "s")
    elif kind == "collected":
        folder = _collected_like(tmp_path / "a")
    else:  # demo_synth's flow is not the images' flow: the export must carry it
        write_skill(tmp_path / "a", "grasp_cube", [7, 3, 12], skill_id=2)
        folder = skill_dir(tmp_path / "a", SUITE, "grasp_cube")
    suite, skill = folder.parent.name, folder.name
    export_hdf5(folder, tmp_path / "out.hdf5", progress=False)
    with h5py.File(tmp_path / "out.hdf5", "r") as f:
        stored_flow = [FLOW_OBS_KEY in f["data"][d]["obs"] for d in f["data"]]
    # The flow is written only where recomputing it from the images would not give it back.
    assert stored_flow == [kind == "synthetic"] * len(stored_flow)
    import_hdf5(tmp_path / "out.hdf5", tmp_path / "b", suite, skill, progress=False)  # no keys: recorded
    _assert_same_folder(folder, skill_dir(tmp_path / "b", suite, skill))


def test_export_layout(tmp_path):
    arrays = write_robomimic(tmp_path / "lift.hdf5")
    import_hdf5(tmp_path / "lift.hdf5", tmp_path / "demos", "robomimic", "lift", state_keys=ROBOMIMIC_STATE,
                image_key="agentview_image", instruction="lift the cube", filter_key="train", progress=False)
    out = export_hdf5(skill_dir(tmp_path / "demos", "robomimic", "lift"), tmp_path / "x" / "lift.hdf5",
                      progress=False)
    assert sorted(p.name for p in out.parent.iterdir()) == ["lift.hdf5"]  # no temporary file left
    with h5py.File(out, "r") as f, h5py.File(tmp_path / "lift.hdf5", "r") as source:
        data = f["data"]
        assert sorted(data.keys()) == ["demo_0", "demo_10"]  # the names they were imported under
        # Every mask of the source, restricted to the demos the folder holds.
        assert [n.decode() for n in f["mask/train"][()]] == ["demo_10", "demo_0"]
        assert f["mask/valid"].shape == (0,) and f["mask/valid"].dtype == source["mask/valid"].dtype
        assert data.attrs["total"] == LENGTHS[0] + LENGTHS[2]
        assert data.attrs["env_args"] == source["data"].attrs["env_args"]  # the source's, unchanged
        assert json.loads(data.attrs["ppl_rl"])["state_keys"] == ROBOMIMIC_STATE
        assert "problem_info" not in data.attrs  # robomimic's files have none; the instruction is in ppl_rl
        assert json.loads(data.attrs["ppl_rl"])["meta"]["instruction"] == "lift the cube"
        for name in ("demo_0", "demo_10"):
            demo, src = data[name], arrays[name]
            t = len(src["actions"])
            assert demo.attrs["num_samples"] == t
            assert demo["obs/agentview_image"].dtype == np.uint8
            np.testing.assert_array_equal(demo["obs/agentview_image"][()], src["agentview_image"])
            for k in ROBOMIMIC_STATE:  # the source's keys, in the source's dtype (float64)
                assert demo["obs"][k].dtype == np.float64
                np.testing.assert_array_equal(demo["obs"][k][()], src[k])
            np.testing.assert_array_equal(demo["actions"][()], src["actions"])
            # The simulator states, not the policy's state vector; rewards and dones as they were.
            for k in ("states", "rewards", "dones"):
                assert demo[k].dtype == source["data"][name][k].dtype
                np.testing.assert_array_equal(demo[k][()], source["data"][name][k][()])
            assert demo["rewards"][()].tolist() == [0.0] * (t - 2) + [1.0, 1.0]
            assert sorted(demo["next_obs"].keys()) == sorted(source["data"][name]["next_obs"].keys())


def test_export_rewards_without_success_information_are_zero(tmp_path):
    write_skill(tmp_path, "grasp_cube", [4, 3])
    out = export_hdf5(skill_dir(tmp_path, SUITE, "grasp_cube"), tmp_path / "g.hdf5", progress=False)
    with h5py.File(out, "r") as f:
        assert sorted(f["data"].keys()) == ["demo_0", "demo_1"] and "mask" not in f
        assert f["data/demo_0/rewards"][()].tolist() == [0.0] * 4
        assert list(f["data/demo_0/obs"].keys()) == ["agentview_rgb", FLOW_OBS_KEY, "state"]
        assert f["data/demo_0/obs/agentview_rgb"].shape == (4, 16, 16, 3)
        # No simulator states to give: the policy's state is obs/state, never `states`.
        assert "states" not in f["data/demo_0"]


def test_export_refuses_bad_targets_and_folders(tmp_path):
    with pytest.raises(HDF5DataError, match="no demo folder at"):
        export_hdf5(tmp_path / "nothing", tmp_path / "x.hdf5")
    write_skill(tmp_path, "grasp_cube", [4])
    folder = skill_dir(tmp_path, SUITE, "grasp_cube")
    (tmp_path / "x.hdf5").write_bytes(b"keep me")
    with pytest.raises(HDF5DataError, match="exists; pass overwrite=True"):
        export_hdf5(folder, tmp_path / "x.hdf5")
    assert (tmp_path / "x.hdf5").read_bytes() == b"keep me"
    export_hdf5(folder, tmp_path / "x.hdf5", overwrite=True, progress=False)
    assert h5py.is_hdf5(str(tmp_path / "x.hdf5"))


# ----------------------------------------------------------------------------- bad input
def _edit(path: Path, edit) -> None:
    with h5py.File(path, "a") as f:
        edit(f)


def _replace(f, name: str, data) -> None:
    del f[name]
    f[name] = data


BAD_INPUT = {
    "missing file": (lambda p: p.unlink(), {}, r"no HDF5 file at '.*missing_file\.hdf5'$"),
    "not hdf5": (lambda p: p.write_text("demo_0,actions\n"), {}, r"is not an HDF5 file$"),
    "no data group": (lambda p: _edit(p, lambda f: f.move("data", "stuff")), {},
                      r"has no 'data' group \(top level: \['stuff'\]\)"),
    "no demo": (lambda p: _edit(p, lambda f: [f["data"].move(k, f"x{k}") for k in list(f["data"].keys())]), {},
                r"no demo_<i> group under 'data'"),
    "no actions": (lambda p: _edit(p, lambda f: f["data/demo_1"].move("actions", "act")), {},
                   r"demo_1 has no 'actions' dataset"),
    "no obs key": (lambda p: _edit(p, lambda f: f["data/demo_2/obs"].move("joint_states", "joints")), {},
                   (r"demo_2 has no obs key 'joint_states'; available obs keys: \['agentview_rgb', 'ee_ori', "
                    r"'ee_pos', 'ee_states', 'eye_in_hand_rgb', 'gripper_states', 'joints'\]")),
    "image channels first": (lambda p: _edit(p, lambda f: _replace(f, "data/demo_0/obs/agentview_rgb",
                                                                   np.zeros((12, 3, SIZE, SIZE), np.uint8))), {},
                             r"demo_0/obs/agentview_rgb is uint8 \(12, 3, 32, 32\); expected \[T, H, W, 3\] uint8"),
    "image float": (lambda p: _edit(p, lambda f: _replace(f, "data/demo_0/obs/agentview_rgb",
                                                          np.zeros((12, SIZE, SIZE, 3), np.float32))), {},
                    r"demo_0/obs/agentview_rgb is float32 .*expected \[T, H, W, 3\] uint8"),
    "lengths differ": (lambda p: _edit(p, lambda f: _replace(f, "data/demo_1/obs/ee_pos", np.zeros((9, 3)))), {},
                       (r"demo_1: lengths differ: actions 10, obs/ee_pos 9, obs/gripper_states 10, "
                        r"obs/joint_states 10, obs/agentview_rgb 10, num_samples 10")),
    "num_samples differs": (lambda p: _edit(p, lambda f: f["data/demo_2"].attrs.modify("num_samples", 5)), {},
                            r"demo_2: lengths differ: .*num_samples 5"),
    "unknown filter key": (lambda p: _edit(p, lambda f: f.create_dataset("mask/train", data=np.array([b"demo_0"]))),
                           {"filter_key": "valid"}, r"unknown filter key 'valid'; valid: \['train'\]"),
    "no mask": (lambda p: None, {"filter_key": "train"}, r"unknown filter key 'train'; valid: none"),
    "no instruction": (lambda p: _edit(p, lambda f: f["data"].attrs.__delitem__("problem_info")), {},
                       r"no instruction: the file has no problem_info.language_instruction"),
    "no state keys": (lambda p: None, {"state_keys": None}, r"no state keys given; obs keys of data/demo_0: \["),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_is_one_clear_line_and_writes_nothing(tmp_path, case):
    path = tmp_path / f"{case.replace(' ', '_')}.hdf5"
    write_libero(path)
    spoil, kwargs, message = BAD_INPUT[case]
    spoil(path)
    kwargs = {"state_keys": LIBERO_STATE, "image_key": "agentview_rgb", **kwargs}
    with pytest.raises(HDF5DataError) as err:
        import_hdf5(path, tmp_path / "demos", "libero_goal", "s", progress=False, **kwargs)
    line = str(err.value)
    assert "\n" not in line and isinstance(err.value, ConfigError)
    assert re.search(message, line), line
    assert not (tmp_path / "demos").exists()


def test_non_empty_folder_is_refused_without_overwrite(tmp_path):
    write_libero(tmp_path / "l.hdf5", lengths=(4,))
    kwargs = {"state_keys": ["ee_pos"], "image_key": "agentview_rgb", "progress": False}
    meta = import_hdf5(tmp_path / "l.hdf5", tmp_path / "demos", "libero_goal", "s", **kwargs)
    write_libero(tmp_path / "l.hdf5", lengths=(6,), seed=5)
    with pytest.raises(HDF5DataError, match="is not empty; pass overwrite=True"):
        import_hdf5(tmp_path / "l.hdf5", tmp_path / "demos", "libero_goal", "s", **kwargs)
    assert _stored(tmp_path / "demos", "libero_goal", "s")[1]["checksum"] == meta["checksum"]  # untouched
    assert import_hdf5(tmp_path / "l.hdf5", tmp_path / "demos", "libero_goal", "s", overwrite=True,
                       **kwargs)["n_steps"] == 6


# ----------------------------------------------------------------------------- the recipes
def _recipe(name: str, monkeypatch):
    monkeypatch.syspath_prepend(str(RECIPES))
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)
    spec.loader.exec_module(module)
    return module


def test_recipes_round_trip_and_bad_input_exit_2(tmp_path, monkeypatch, capsys):
    importer, exporter = _recipe("import_hdf5", monkeypatch), _recipe("export_hdf5", monkeypatch)
    write_libero(tmp_path / "l.hdf5")
    common = [str(tmp_path / "l.hdf5"), "--suite", "libero_goal", "--skill", "s", "--image-key", "agentview_rgb",
              "--image-size", str(SIZE), "--out", str(tmp_path / "demos"), "--no-progress"]
    with pytest.raises(SystemExit) as exit_:
        run_cli(importer.main, [*common, "--state-keys", "ee_pos,gripper,joint_states"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("error: ") and "demo_0 has no obs key 'gripper'; available obs keys: [" in err
    assert not (tmp_path / "demos").exists()

    with pytest.raises(SystemExit) as exit_:
        run_cli(importer.main, [*common, "--state-keys", "ee_pos,gripper_states"])
    assert exit_.value.code == 0
    folder = skill_dir(tmp_path / "demos", "libero_goal", "s")
    assert "imported 3 demos (33 steps)" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_:
        run_cli(exporter.main, [str(folder), str(tmp_path / "s.hdf5"), "--no-progress"])
    assert exit_.value.code == 0
    with pytest.raises(SystemExit) as exit_:  # the file exists now
        run_cli(exporter.main, [str(folder), str(tmp_path / "s.hdf5")])
    assert exit_.value.code == 2 and capsys.readouterr().err.count("\n") == 1
    with pytest.raises(SystemExit) as exit_:
        run_cli(importer.main, [str(tmp_path / "s.hdf5"), "--suite", "libero_goal", "--skill", "s",
                                "--image-size", str(SIZE), "--out", str(tmp_path / "again"), "--no-progress"])
    assert exit_.value.code == 0
    _assert_same_folder(folder, skill_dir(tmp_path / "again", "libero_goal", "s"))
