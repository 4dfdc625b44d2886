"""Nothing half-written survives: stale temporaries are reported and cleaned, --force replaces in one step,
a full disk is detected before the memory-mapped write."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
import time
from collections import namedtuple

import numpy as np
import pytest

from btfbench.data import files
from btfbench.data.files import atomic_folder, clean_stale, stale_siblings

from .conftest import assert_one_error, leftovers, run_cli


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_rule_dead_owner_old_age_live_owner(tmp_path):
    target = tmp_path / "out"
    dead = tmp_path / f".out.partial-{_dead_pid()}-0123abcd"
    live = tmp_path / f".out.partial-{os.getppid()}-89abcdef"
    legacy_old = tmp_path / ".out.partial-deadbeef"              # no pid: stale only when old
    legacy_new = tmp_path / ".out.old-cafef00d"
    other = tmp_path / f".other.partial-{_dead_pid()}-00000000"  # another path's sibling
    foreign = tmp_path / f".out.partial-{_dead_pid()}@ffffff-11111111"   # another machine: age rule only
    mine = files.tmp_sibling(target)
    for d in (dead, live, legacy_old, legacy_new, other, foreign, mine):
        d.mkdir()
    past = time.time() - files.STALE_AGE_S - 10
    os.utime(legacy_old, (past, past))
    assert stale_siblings(target) == sorted([dead, legacy_old])
    target.mkdir()
    clean_stale(target)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["out", live.name, legacy_new.name, other.name,
                                                                 foreign.name, mine.name])


def test_next_write_removes_stale_partials(tmp_path):
    target = tmp_path / "out"
    stale = tmp_path / f".out.partial-{_dead_pid()}-0123abcd"
    stale.mkdir()
    (stale / "data.npy").write_bytes(b"x" * 100)
    with atomic_folder(target) as tmp:
        (tmp / "a").write_text("1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_stale_old_copy_is_restored_when_the_path_is_missing(tmp_path):
    """A kill between the two renames of a fallback replacement left only ``.NAME.old-*``: it comes back."""
    old = tmp_path / f".out.old-{_dead_pid()}-0123abcd"
    old.mkdir()
    (old / "a").write_text("previous")
    clean_stale(tmp_path / "out")
    assert (tmp_path / "out" / "a").read_text() == "previous" and leftovers(tmp_path) == []


def test_force_replacement_leaves_a_complete_folder(tmp_path, monkeypatch):
    target = tmp_path / "out"
    for content in ("1", "2"):
        with atomic_folder(target, overwrite=True) as tmp:
            (tmp / "a").write_text(content)
    assert (target / "a").read_text() == "2" and leftovers(tmp_path) == []
    monkeypatch.setattr(files, "_exchange", lambda a, b: False)       # the two-rename fallback
    with atomic_folder(target, overwrite=True) as tmp:
        (tmp / "a").write_text("3")
    assert (target / "a").read_text() == "3" and leftovers(tmp_path) == []


def test_exception_inside_a_writer_removes_the_temporary(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with atomic_folder(tmp_path / "out") as tmp:
            (tmp / "a").write_text("1")
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        with files.atomic_file(tmp_path / "f") as tmp:
            tmp.write_text("1")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_info_reports_stale_partial_output(tmp_path, capsys, tiny_native):
    stale = tiny_native.parent / f".{tiny_native.name}.partial-{_dead_pid()}-0123abcd"
    stale.mkdir()
    code, out, _ = run_cli(capsys, "info", tiny_native)
    assert code == 0 and "stale_partial_output" in out and stale.name in out
    missing = tmp_path / "never"
    (tmp_path / f".never.partial-{_dead_pid()}-0123abcd").mkdir()
    code, _, err = run_cli(capsys, "info", missing)
    assert code == 2
    assert_one_error(err, "info", "does not exist", "stale partial output")


_Usage = namedtuple("_Usage", "total used free")


def test_full_disk_is_detected_before_the_memmap(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(shutil, "disk_usage", lambda p: _Usage(10 << 20, 9 << 20, 1 << 20))
    out = tmp_path / "g"
    code, _, err = run_cli(capsys, "generate", "flat", "--texels", "8", "-o", out, "--quiet")
    assert code == 3
    assert_one_error(err, "generate", str(out), "no space left on device: needs")
    assert not out.exists() and leftovers(tmp_path) == []


def test_fallocate_enospc_is_a_clear_error(tmp_path, monkeypatch):
    from btfbench.data.directions import ubo2003
    from btfbench.data.io.native import NativeWriter

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    s = ubo2003()
    with pytest.raises(OSError, match="no space left on device") as info:
        NativeWriter(tmp_path / "n", (1, 81, 2, 2, 3), s.__class__("v", s.theta[:1], s.phi[:1]), s, "n")
    assert info.value.errno == errno.ENOSPC and list(tmp_path.iterdir()) == []
    assert np.dtype("float32")  # numpy untouched by the patch


def test_fit_checks_free_space_before_fitting(tmp_path, capsys, tiny_native, monkeypatch):
    import btfbench.fitting.driver as driver

    def no_fit(*a, **k):
        raise AssertionError("fitted before the free-space check")

    monkeypatch.setattr(driver, "fit_btf", no_fit)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: _Usage(10 << 20, 10 << 20, 0))
    code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", tmp_path / "f", "--quiet")
    assert code == 3
    assert_one_error(err, "fit", "no space left on device: needs")
    assert not (tmp_path / "f").exists() and leftovers(tmp_path) == []


@pytest.mark.parametrize("stage", ["content_hash", "replace_path"])
def test_interrupt_while_the_native_writer_closes_leaves_nothing(tmp_path, monkeypatch, stage):
    """Ctrl-C (or SIGTERM's Terminated) during the hash or the rename of a finished native write: no output, no
    temporary folder (the hash of a large BTF takes seconds, a window a real signal hit)."""
    from btfbench.data.directions import ubo2003
    from btfbench.data.io import native

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(native, stage, interrupted)
    s = ubo2003()
    out = tmp_path / "n"
    with pytest.raises(KeyboardInterrupt):
        with native.NativeWriter(out, (1, 81, 2, 2, 3), s.__class__("v", s.theta[:1], s.phi[:1]), s, "n") as w:
            w.data[:] = 0.5
    assert not out.exists() and leftovers(tmp_path) == [] and list(tmp_path.iterdir()) == []
