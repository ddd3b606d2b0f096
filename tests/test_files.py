"""Result files are written whole or not at all, with ordinary permissions."""

from __future__ import annotations

import os
import stat

import pytest

from terrainflight._util.files import atomic_write, atomic_write_text


def test_failed_write_leaves_the_old_file_and_no_fragment(tmp_path):
    target = tmp_path / "plan.json"
    atomic_write_text(target, '{"status": "optimal"}\n')

    def broken(fh) -> None:
        fh.write('{"status": "half')
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        atomic_write(target, broken)
    assert target.read_text() == '{"status": "optimal"}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.json"]


def test_permissions_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "sub" / "flight.csv", "t\n0\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert path.read_text() == "t\n0\n"
