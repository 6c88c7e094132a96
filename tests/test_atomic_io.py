import os
import stat

import pytest

from any2policy.common.io import atomic_dir, atomic_path, atomic_write_json, clean_stale_tmp


def test_atomic_write_gives_normal_permissions_and_no_leftovers(tmp_path):
    target = tmp_path / "a" / "x.json"
    atomic_write_json(target, {"k": 1})
    mode = stat.S_IMODE(os.stat(target).st_mode)
    mask = os.umask(0)
    os.umask(mask)
    assert mode == 0o666 & ~mask
    assert [p.name for p in target.parent.iterdir()] == ["x.json"]


def test_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "x.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]


def test_atomic_dir_replaces_whole_and_stale_tmp_is_cleaned(tmp_path):
    target = tmp_path / "shard"
    with atomic_dir(target) as d:
        (d / "f").write_text("1")
    assert (target / "f").read_text() == "1"
    (tmp_path / ".shard.abc.tmp").mkdir()
    assert clean_stale_tmp(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard"]
