"""Special files and resources: FIFOs and devices are refused without being opened (nothing blocks), a full disk
fails before a memory-mapped write, a name too long fails before any work, the file-size limit is named."""

from __future__ import annotations

import collections
import errno
import os
import shutil
import signal
import subprocess
import sys

import pytest

from .conftest import REPO, assert_one_error, child_env, leftovers, run_cli


@pytest.fixture
def no_hang():
    """Fail the test (instead of hanging the suite) when a call blocks for 30 s."""
    def on_alarm(signum, frame):
        raise TimeoutError("blocked on a special file")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(30)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def test_a_fifo_as_data_is_refused_without_blocking(tmp_path, capsys, no_hang):
    fifo = tmp_path / "data.btfn"
    os.mkfifo(fifo)
    for argv in (["fit", fifo, "--model", "ptm", "-o", tmp_path / "f", "--quiet"], ["info", fifo],
                 ["convert", fifo, "-o", tmp_path / "c.btfn"]):
        code, _, err = run_cli(capsys, *argv)
        assert code == 2
        assert_one_error(err, argv[0], "data.btfn", "is a FIFO, not a regular file or folder")


def test_a_fifo_inside_a_store_or_capture_is_refused(tmp_path, capsys, tiny_native, no_hang):
    data = tiny_native / "data.npy"
    data.unlink()
    os.mkfifo(data)
    code, _, err = run_cli(capsys, "info", tiny_native)
    assert code == 2
    assert_one_error(err, "info", "data.npy", "is a FIFO")
    rti = tmp_path / "rti"
    rti.mkdir()
    os.mkfifo(rti / "dirs.lp")                                       # a light list that would never end
    code, _, err = run_cli(capsys, "info", rti)
    assert code == 2
    assert_one_error(err, "info", "dirs.lp", "is a FIFO")
    config = tmp_path / "c.toml"
    os.mkfifo(config)
    code, _, err = run_cli(capsys, "run", config, "--out", tmp_path / "out")
    assert code == 2
    assert_one_error(err, "run", "c.toml", "is a FIFO")


def test_a_device_as_data_is_refused(capsys, no_hang):
    code, _, err = run_cli(capsys, "info", "/dev/zero")              # would read forever
    assert code == 2
    assert_one_error(err, "info", "/dev/zero", "is a character device")


def test_a_name_too_long_fails_before_any_work(tmp_path, capsys, tiny_native):
    out = tmp_path / ("a" * 245 + ".png")                             # legal, but not with the temporary's suffix
    code, _, err = run_cli(capsys, "render", tiny_native, "--device", "cpu", "--size", "4", "-o", out)
    assert code == 2
    assert_one_error(err, "render", "the name is 249 bytes", "at most")
    assert leftovers(tmp_path) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["tiny.btfn"]


def test_a_full_disk_fails_before_the_memory_mapped_npy(tmp_path, capsys, tiny_native, monkeypatch):
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(1 << 30, 1 << 30, 1000))
    code, _, err = run_cli(capsys, "convert", tiny_native, "-o", tmp_path / "x.npy", "--quiet")
    assert code == 3
    assert_one_error(err, "convert", "x.npy", "no space left on device")
    assert leftovers(tmp_path) == [] and not (tmp_path / "x.npy").exists()


@pytest.mark.skipif(not hasattr(os, "posix_fallocate"), reason="no posix_fallocate")
def test_blocks_are_reserved_before_the_memory_mapped_npy(tmp_path, capsys, tiny_native, monkeypatch):
    """What a full disk does after the free-space check passed: ENOSPC from the reservation, never SIGBUS."""
    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    code, _, err = run_cli(capsys, "convert", tiny_native, "-o", tmp_path / "x.npy", "--quiet")
    assert code == 3
    assert_one_error(err, "convert", "no space left on device")
    assert leftovers(tmp_path) == [] and not (tmp_path / "x.npy").exists()


def test_the_file_size_limit_is_named(tmp_path, tiny_native):
    out = tmp_path / "x.npy"                                  # ulimit -f 4: 4 KiB, less than the 17 KB array
    proc = subprocess.run(f"ulimit -f 4 && exec {sys.executable} -m btfbench.cli convert {tiny_native} -o {out} --quiet",
                          shell=True, executable="/bin/bash", capture_output=True, text=True, env=child_env(), cwd=REPO,
                          timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert_one_error(proc.stderr, "convert", "file-size limit", "ulimit -f")
    assert leftovers(tmp_path) == [] and not out.exists()


def test_efbig_message():
    from btfbench.cli import error_message

    text = error_message(OSError(errno.EFBIG, "File too large", "/out/x.npy"))
    assert text == "/out/x.npy: file too large: the file-size limit of this process (ulimit -f) was reached"
