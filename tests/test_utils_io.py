import os
import stat

import pytest

from monoforce.utils.io import atomic_write, atomic_write_text


def test_atomic_write_replaces_whole_file_and_keeps_old_on_error(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_write(p, "w") as f:
            f.write("half")
            raise RuntimeError("interrupted")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["a.txt"]  # no temporary left behind
    atomic_write_text(p, "new")
    assert p.read_text() == "new"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o666 & ~mask  # the permissions a plain open() gives


def test_batch_field_reads_dicts_and_objects_alike():
    from types import SimpleNamespace

    from monoforce.utils.batch import batch_field

    assert batch_field({"a": 1}, "a") == 1 and batch_field(SimpleNamespace(a=1), "a") == 1
    assert batch_field({}, "a") is None and batch_field(SimpleNamespace(), "a", 7) == 7
