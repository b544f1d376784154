"""Output files: whole or absent, never partial, with ordinary permissions."""
import os
import stat

import pytest

from sdt6d_warp._io import atomic_write_bytes, atomic_write_text


def test_write_replaces_whole_file_with_umask_permissions(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")
    atomic_write_text(target, "new contents")
    assert target.read_text() == "new contents"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_failed_write_leaves_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")

    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # the write itself fails
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_missing_folder_is_named_unless_asked_to_create(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write_bytes(tmp_path / "a" / "b.bin", b"x")
    atomic_write_bytes(tmp_path / "a" / "b.bin", b"x", make_parents=True)
    assert (tmp_path / "a" / "b.bin").read_bytes() == b"x"
