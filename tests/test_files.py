"""Atomic writes (contactjax._files): all or nothing, no temporary file left behind."""

import pytest

from contactjax._files import atomic_open, atomic_write_bytes, atomic_write_text


def test_write_replaces_the_file(tmp_path):
    path = tmp_path / "a.json"
    atomic_write_text(path, "old")
    atomic_write_bytes(path, b"new \xce\xb1")
    assert path.read_bytes() == b"new \xce\xb1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_failure_midway_keeps_the_previous_file(tmp_path):
    path = tmp_path / "a.bin"
    atomic_write_bytes(path, b"previous")
    with pytest.raises(RuntimeError, match="disk full"), atomic_open(path) as f:
        f.write(b"half of the new")
        f.flush()
        assert f.name != str(path) and open(f.name, "rb").read() == b"half of the new"
        raise RuntimeError("disk full")
    assert path.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_failure_on_a_new_file_leaves_nothing(tmp_path):
    with pytest.raises(KeyboardInterrupt), atomic_open(tmp_path / "new.txt") as f:
        f.write(b"x")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
