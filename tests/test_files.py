"""Atomic writes (sim_bridge.files): the old file or the new one, never a part."""

from __future__ import annotations

import pytest

from sim_bridge.files import atomic_open, atomic_write_text


def test_a_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "sub" / "f.txt"
    atomic_write_text(path, "old")
    with pytest.raises(RuntimeError), atomic_open(path, "w") as fh:
        fh.write("half of the new")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "old"
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.txt"]
    with atomic_open(path, "w") as fh:
        fh.write("new")
    assert path.read_text() == "new"
    with pytest.raises(ValueError, match="writes"):
        with atomic_open(path, "r"):
            pass
