"""Demo folders: round trip, atomic overwrite, and clear errors on damaged folders."""

from __future__ import annotations

import json

import pytest
import torch
from demo_synth import SUITE, synthetic_episode, write_skill

from ppl_rl.data.storage import (
    FORMAT_VERSION,
    META_FILE,
    DemoDatasetError,
    DemoWriter,
    open_demo_folder,
    skill_dir,
)
from ppl_rl.keys import ACTION, EPISODE, FLOW, IMAGE, SKILL_ID, STATE, STEP


def test_round_trip_values_and_meta(tmp_path):
    meta = write_skill(tmp_path, "grasp_cube", [4, 6], skill_id=3, instruction="grasp the cube")
    data, meta2 = open_demo_folder(skill_dir(tmp_path, SUITE, "grasp_cube"))
    assert meta2 == json.loads((skill_dir(tmp_path, SUITE, "grasp_cube") / META_FILE).read_text())
    assert meta["n_episodes"] == 2 and meta["n_steps"] == 10 and meta["episode_lengths"] == [4, 6]
    assert meta["format_version"] == FORMAT_VERSION and meta["instruction"] == "grasp the cube"
    expected = torch.cat([synthetic_episode(0, 4, 3), synthetic_episode(1, 6, 3)])
    assert data.batch_size == torch.Size([10])
    torch.testing.assert_close(data[STATE].clone(), expected[STATE], rtol=0, atol=0)
    torch.testing.assert_close(data[ACTION].clone(), expected[ACTION], rtol=0, atol=0)
    assert torch.equal(data[IMAGE].clone(), expected[IMAGE])
    assert data[FLOW].dtype == torch.float16  # halves the disk use
    torch.testing.assert_close(data[FLOW].float(), expected[FLOW], rtol=0, atol=1e-3)
    assert data[EPISODE].tolist() == [0] * 4 + [1] * 6
    assert data[STEP].tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 4, 5]
    assert data[SKILL_ID].tolist() == [3] * 10


def test_checksum_is_a_function_of_the_arrays(tmp_path):
    a = write_skill(tmp_path / "a", "s", [4, 6])
    b = write_skill(tmp_path / "b", "s", [4, 6])
    c = write_skill(tmp_path / "c", "s", [4, 6], offset=1.0)
    assert a["checksum"] == b["checksum"]
    assert a["checksum"] != c["checksum"]


def test_non_empty_folder_refused_without_overwrite(tmp_path):
    write_skill(tmp_path, "s", [3])
    path = skill_dir(tmp_path, SUITE, "s")
    with pytest.raises(FileExistsError, match="overwrite=True") as e:
        write_skill(tmp_path, "s", [5])
    assert str(path) in str(e.value)
    meta = write_skill(tmp_path, "s", [5, 2], overwrite=True)
    assert meta["n_steps"] == 7 and open_demo_folder(path)[1]["n_steps"] == 7
    assert sorted(p.name for p in path.parent.iterdir()) == ["s"]  # no temp sibling left


def test_crash_during_overwrite_keeps_old_folder(tmp_path):
    write_skill(tmp_path, "s", [3])
    path = skill_dir(tmp_path, SUITE, "s")
    with pytest.raises(RuntimeError, match="simulated crash"), DemoWriter(path, capacity=10, overwrite=True) as w:
        w.add_episode(synthetic_episode(0, 4))
        raise RuntimeError("simulated crash")
    _, meta = open_demo_folder(path)
    assert meta["n_steps"] == 3
    assert sorted(p.name for p in path.parent.iterdir()) == ["s"]


def test_writer_rejects_bad_episodes(tmp_path):
    with DemoWriter(tmp_path / "s", capacity=4) as w:
        ep = synthetic_episode(0, 3)
        with pytest.raises(ValueError, match="lacks keys"):
            w.add_episode(ep.exclude(ACTION))
        with pytest.raises(ValueError, match="alone; .* stored together or not at all"):
            w.add_episode(ep.exclude(FLOW))
        with pytest.raises(ValueError, match="uint8"):
            w.add_episode(ep.set(IMAGE, ep[IMAGE].float()))
        w.add_episode(synthetic_episode(0, 3))
        with pytest.raises(ValueError, match="capacity 4 exceeded"):
            w.add_episode(synthetic_episode(1, 3))


def _array_file(folder, key):
    # tensordict.memmap layout: one ``.memmap`` file per key, nested keys as sub-folders.
    parts = key if isinstance(key, tuple) else (key,)
    return folder / "storage" / ("/".join(parts) + ".memmap")


@pytest.fixture
def folder(tmp_path):
    write_skill(tmp_path, "s", [4, 6])
    return skill_dir(tmp_path, SUITE, "s")


def test_missing_folder(tmp_path):
    with pytest.raises(DemoDatasetError, match="no demo folder") as e:
        open_demo_folder(tmp_path / "nope")
    assert "nope" in str(e.value)


def test_missing_meta_means_incomplete(folder):
    (folder / META_FILE).unlink()
    with pytest.raises(DemoDatasetError, match="incomplete") as e:
        open_demo_folder(folder)
    assert META_FILE in str(e.value)


def test_missing_array_file(folder):
    f = _array_file(folder, ACTION)
    f.unlink()
    with pytest.raises(DemoDatasetError, match="missing") as e:
        open_demo_folder(folder)
    assert str(f) in str(e.value)


def test_truncated_file(folder):
    f = _array_file(folder, IMAGE)
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.raises(DemoDatasetError, match="truncated") as e:
        open_demo_folder(folder)
    assert str(f) in str(e.value)


def test_checksum_mismatch(folder):
    f = _array_file(folder, STATE)
    raw = bytearray(f.read_bytes())
    raw[5] ^= 0xFF  # same size, different bytes
    f.write_bytes(bytes(raw))
    with pytest.raises(DemoDatasetError, match="checksum mismatch") as e:
        open_demo_folder(folder)
    assert str(f) in str(e.value)
    open_demo_folder(folder, verify=False)  # sizes only: opens


def test_incompatible_format_version(folder):
    meta = json.loads((folder / META_FILE).read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    (folder / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(DemoDatasetError, match="version") as e:
        open_demo_folder(folder)
    assert META_FILE in str(e.value)


def test_unreadable_meta(folder):
    (folder / META_FILE).write_text("{not json")
    with pytest.raises(DemoDatasetError, match="unreadable"):
        open_demo_folder(folder)


def test_state_only_folder_round_trips_and_mixing_is_refused(tmp_path):
    path = skill_dir(tmp_path, SUITE, "s")
    with DemoWriter(path, capacity=10) as w:
        w.add_episode(synthetic_episode(0, 4).exclude(IMAGE, FLOW))
        with pytest.raises(ValueError, match="carries images, the earlier ones do not"):
            w.add_episode(synthetic_episode(1, 3))
        w.add_episode(synthetic_episode(1, 3).exclude(IMAGE, FLOW))
        w.finalize({"skill": "s"})
    data, meta = open_demo_folder(path)
    assert IMAGE not in data.keys(True, True) and FLOW not in data.keys(True, True) and meta["n_steps"] == 7
    assert torch.equal(data[STATE][4:], synthetic_episode(1, 3)[STATE])


def test_failed_write_leaves_no_folder_it_created(tmp_path):
    # The writer creates <root>/<suite>/ for its temporary folder; an abort removes it again,
    # but never a folder that was there before.
    with pytest.raises(RuntimeError, match="reading failed"), DemoWriter(tmp_path / "a" / "b" / "s", capacity=4) as w:
        w.add_episode(synthetic_episode(0, 3))
        raise RuntimeError("reading failed")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()
    with DemoWriter(tmp_path / "kept" / "suite" / "s", capacity=4) as w:
        w.abort()
    assert list(tmp_path.iterdir()) == [tmp_path / "kept"] and list((tmp_path / "kept").iterdir()) == []
