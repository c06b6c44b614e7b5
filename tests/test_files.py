"""Atomic writes: all or nothing, with an ordinary file mode."""

from __future__ import annotations

import os

import pytest

from p3bench.common.files import atomic_path, read_json, write_json


def test_atomic_write_is_all_or_nothing_with_the_umask_mode(tmp_path):
    destination = tmp_path / "sub" / "result.json"
    write_json(destination, {"a": 1})
    assert read_json(destination) == {"a": 1}
    umask = os.umask(0)
    os.umask(umask)
    assert destination.stat().st_mode & 0o777 == 0o666 & ~umask
    with pytest.raises(RuntimeError), atomic_path(destination) as temporary:
        temporary.write_text("half")
        raise RuntimeError("interrupted")
    assert read_json(destination) == {"a": 1}  # the old file is untouched, and no temporary is left
    assert sorted(path.name for path in destination.parent.iterdir()) == ["result.json"]
