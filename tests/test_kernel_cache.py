"""The C kernel's build cache never loads a library that another user could have planted.

A planted library is a real shared object whose constructor writes a marker file as soon as it is
loaded: if the marker appears, code from the planted file ran inside the test process.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import pytest

from monoforce.physics import kernel

CC = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
pytestmark = pytest.mark.skipif(not CC or os.environ.get("MONOFORCE_KERNEL", "1") == "0",
                                reason="needs a C compiler and the kernel enabled")


def _evil_library(tmp_path: Path, marker: Path) -> Path:
    src = tmp_path / "evil.c"
    src.write_text('#include <stdio.h>\n__attribute__((constructor)) static void planted(void) {\n'
                   f'  FILE *f = fopen("{marker}", "w"); if (f) {{ fputs("ran", f); fclose(f); }}\n}}\n')
    lib = tmp_path / "evil.so"
    subprocess.run([CC, "-shared", "-fPIC", "-o", str(lib), str(src)], check=True, capture_output=True)
    return lib


@pytest.fixture
def fresh_kernel(monkeypatch, tmp_path):
    """A kernel module state with nothing loaded, its caches under tmp_path: (user cache, system temp)."""
    monkeypatch.setattr(kernel, "_state", {})
    monkeypatch.delenv("MONOFORCE_KERNEL", raising=False)
    user_cache, system_tmp = tmp_path / "user-cache", tmp_path / "system-tmp"
    system_tmp.mkdir()
    monkeypatch.setenv("MONOFORCE_CACHE", str(user_cache))
    monkeypatch.setattr(tempfile, "tempdir", str(system_tmp))
    return user_cache, system_tmp


def _plant(evil: Path, folder: Path, mode: int, with_record: bool = True) -> Path:
    """Put ``evil`` where the kernel would look for its library under ``folder`` (a kernels/ folder)."""
    target = folder / kernel._build_key(CC) / kernel._LIB_NAME
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(evil, target)
    if with_record:  # an attacker can write a matching hash record as easily as the library
        target.with_name(target.name + ".sha256").write_text(kernel._sha256(target) + "\n")
    for p in (folder.parent, folder, target.parent):
        os.chmod(p, mode)
    return target


def test_a_library_planted_in_the_world_writable_fallback_is_refused(fresh_kernel, tmp_path):
    user_cache, system_tmp = fresh_kernel
    marker = tmp_path / "PLANTED_CODE_RAN"
    evil = _evil_library(tmp_path, marker)
    # the per-user cache is a group/world-writable folder (unusable), so the fallback in the system temp
    # folder is next -- where another user planted a library, in folders anyone can write
    user_cache.mkdir()
    os.chmod(user_cache, 0o777)
    _plant(evil, system_tmp / f"monoforce-{os.getuid()}" / "kernels", 0o777)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert kernel.available(), kernel.unavailable_reason()
    assert not marker.exists(), "the planted library was loaded"
    text = " ".join(str(w.message) for w in caught)
    assert "refused" in text and "writable by group or others" in text
    # the library that was loaded is the real kernel (it has the kernel's entry points)
    assert hasattr(kernel._load(), "mf_forward_f32")


@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() != 0, reason="chown to another user needs root")
def test_a_folder_owned_by_another_user_is_refused(fresh_kernel, tmp_path):
    user_cache, system_tmp = fresh_kernel
    marker = tmp_path / "PLANTED_CODE_RAN"
    evil = _evil_library(tmp_path, marker)
    for folder in (user_cache, system_tmp / f"monoforce-{os.getuid()}" / "kernels"):
        target = _plant(evil, folder, 0o755)  # not writable by others, but not ours either
        for p in (folder.parent, folder, target.parent, target, target.with_name(target.name + ".sha256")):
            os.chown(p, 65534, 65534)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert kernel.available(), kernel.unavailable_reason()
    assert not marker.exists(), "the planted library was loaded"
    assert "owned by uid 65534" in " ".join(str(w.message) for w in caught)


def test_a_replaced_library_in_the_private_cache_is_rebuilt_not_loaded(fresh_kernel, tmp_path):
    user_cache, _ = fresh_kernel
    assert kernel.available(), kernel.unavailable_reason()
    lib = user_cache / "kernels" / kernel._build_key(CC) / kernel._LIB_NAME
    # folders the kernel creates are private
    for p in (user_cache, user_cache / "kernels", lib.parent):
        assert (p.stat().st_mode & 0o777) == 0o700, (p, oct(p.stat().st_mode))
    good = kernel._sha256(lib)
    assert lib.with_name(lib.name + ".sha256").read_text().strip() == good
    # the file changes behind the cache's back (no matching record): next process must not load it
    marker = tmp_path / "PLANTED_CODE_RAN"
    tmp = lib.with_name("swap")
    shutil.copy(_evil_library(tmp_path, marker), tmp)
    os.replace(tmp, lib)  # a new file (the loaded library stays mapped: overwriting it in place would crash us)
    kernel._state.clear()
    assert kernel.available(), kernel.unavailable_reason()
    assert not marker.exists(), "the replaced library was loaded"
    assert kernel._sha256(lib) == good  # rebuilt in place


def test_a_world_writable_library_file_is_refused(fresh_kernel, tmp_path):
    user_cache, _ = fresh_kernel
    assert kernel.available()
    lib = user_cache / "kernels" / kernel._build_key(CC) / kernel._LIB_NAME
    os.chmod(lib, 0o777)
    with pytest.raises(kernel.UnsafeCacheError, match="writable by group or others"):
        kernel._verified(lib)
