"""Atomic writes and JSON helpers (btfbench.data.files): the one implementation every writer uses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.data.files import atomic_file, atomic_folder, atomic_write_text, json_safe, to_json


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_atomic_file_replaces_only_when_complete(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "one")
    with pytest.raises(RuntimeError):
        with atomic_file(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "one" and _leftovers(tmp_path) == []
    with pytest.raises(FileExistsError, match="out.txt"):
        with atomic_file(target, overwrite=False):
            pass


def test_atomic_folder_swaps_whole_folders_and_cleans_up(tmp_path):
    target = tmp_path / "fit"
    with atomic_folder(target) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(KeyboardInterrupt):
        with atomic_folder(target, overwrite=True) as tmp:
            (tmp / "b").write_text("2")
            raise KeyboardInterrupt
    assert sorted(p.name for p in target.iterdir()) == ["a"] and _leftovers(tmp_path) == []
    with atomic_folder(target, overwrite=True) as tmp:
        (tmp / "b").write_text("2")
    assert sorted(p.name for p in target.iterdir()) == ["b"] and _leftovers(tmp_path) == []


def test_json_helpers():
    obj = {"a": np.float32(1.5), "b": np.arange(3), "c": [float("nan"), np.inf, 2.0], "d": (np.int64(4),)}
    assert json.loads(to_json(json_safe(obj))) == {"a": 1.5, "b": [0, 1, 2], "c": [None, None, 2.0], "d": [4]}
    with pytest.raises(TypeError, match="not JSON-serialisable: object"):
        to_json({"x": object()})
