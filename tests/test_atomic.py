import os

import pytest

from crossview.io.atomic import atomic_dir, atomic_path, remove_stale_temporaries, write_json, write_text


def test_failed_write_leaves_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_temporary_keeps_suffix_and_is_renamed(tmp_path):
    target = tmp_path / "sub" / "dsm.tif"
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".tif" and tmp.parent == target.parent and tmp != target
        tmp.write_bytes(b"x")
    assert target.read_bytes() == b"x"


def test_writer_that_writes_nothing_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        with atomic_path(tmp_path / "a.json"):
            pass
    assert not (tmp_path / "a.json").exists()


def test_atomic_dir_replaces_whole_folder(tmp_path):
    final = tmp_path / "sparse"
    final.mkdir()
    (final / "stale.bin").write_text("s")
    with atomic_dir(final) as tmp:
        (tmp / "cameras.bin").write_text("c")
    assert sorted(p.name for p in final.iterdir()) == ["cameras.bin"]
    with pytest.raises(ValueError):
        with atomic_dir(final) as tmp:
            (tmp / "x").write_text("x")
            raise ValueError
    assert sorted(p.name for p in final.iterdir()) == ["cameras.bin"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]


def test_stale_temporaries_are_swept(tmp_path):
    (tmp_path / f".dsm.tmp-{os.getpid()}-abcd.tif").write_text("x")
    (tmp_path / "keep.tif").write_text("k")
    assert remove_stale_temporaries(tmp_path) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["keep.tif"]


def test_write_json_handles_numpy(tmp_path):
    import json

    import numpy as np

    write_json(tmp_path / "a.json", {"a": np.float32(1.5), "b": np.arange(3)})
    assert json.loads((tmp_path / "a.json").read_text()) == {"a": 1.5, "b": [0, 1, 2]}


def test_scratch_dir_is_removed_after_use_and_swept_after_a_kill(tmp_path):
    from crossview.io.atomic import remove_stale_temporaries, scratch_dir

    with pytest.raises(RuntimeError):
        with scratch_dir(tmp_path, "points") as d:
            (d / "xyz.npy").write_bytes(b"x")
            raise RuntimeError("task failed")
    assert list(tmp_path.iterdir()) == []
    with scratch_dir(tmp_path, "points") as d:
        (d / "xyz.npy").write_bytes(b"x")
        # What a killed run leaves behind carries the temporary pattern the next run sweeps.
        assert remove_stale_temporaries(tmp_path) == 1 and not d.exists()
