"""Atomic output: all files published or none, usual permissions, one-line errors."""

import os
from pathlib import Path

import pytest

from stiffbayes._io import atomic_write_bytes, atomic_write_many
from stiffbayes.errors import DataError, StiffbayesError


def test_written_file_has_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        out = atomic_write_bytes(tmp_path / "a.bin", b"xyz")
    finally:
        os.umask(old)
    assert out.read_bytes() == b"xyz"
    assert (out.stat().st_mode & 0o777) == 0o644


def test_failure_in_second_writer_publishes_nothing(tmp_path):
    first = tmp_path / "table.csv"
    first.write_text("old")

    def boom(tmp):
        raise OSError(28, "No space left on device")

    with pytest.raises(DataError, match=r"side.toml: cannot write \(No space left on device\)"):
        atomic_write_many({first: lambda t: Path(t).write_text("new"), tmp_path / "side.toml": boom}, error=DataError)
    assert first.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.csv"]


def test_missing_folder_is_one_line(tmp_path):
    with pytest.raises(StiffbayesError, match="cannot write .folder .* does not exist"):
        atomic_write_bytes(tmp_path / "nope" / "x.png", b"")
