"""A native store's content hash is checked when data is read for a fit or a score, and by ``btfbench verify``."""

from __future__ import annotations

import json
import types

import pytest

from btfbench.data.errors import BTFFormatError
from btfbench.data.io.native import load_native, verify_content

from .conftest import assert_one_error, leftovers, run_cli, tamper


def test_verify_ok_then_mismatch(tiny_native, capsys):
    code, out, err = run_cli(capsys, "verify", tiny_native)
    assert code == 0 and "ok, sha256:" in out, err
    tamper(tiny_native)
    code, out, err = run_cli(capsys, "verify", tiny_native)
    assert code == 2 and out == ""
    assert_one_error(err, "verify", "data.npy", "content hash mismatch")


def test_verify_refuses_other_sources(tmp_path, capsys):
    code, _, err = run_cli(capsys, "verify", tmp_path / "missing")
    assert code == 2
    assert_one_error(err, "verify", "does not exist")


def test_fit_and_score_refuse_changed_data(tiny_native, tmp_path, capsys):
    fit = tmp_path / "f"
    assert run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", fit, "--quiet")[0] == 0
    tamper(tiny_native)
    code, out, err = run_cli(capsys, "score", tiny_native, fit, "--json")
    assert code == 2 and out == ""
    assert_one_error(err, "score", "content hash mismatch")
    code, _, err = run_cli(capsys, "fit", tiny_native, "--model", "ptm", "-o", tmp_path / "g", "--quiet")
    assert code == 2
    assert_one_error(err, "fit", "content hash mismatch")
    assert not (tmp_path / "g").exists() and leftovers(tmp_path) == []
    code, out, _ = run_cli(capsys, "score", tiny_native, fit, "--json", "--no-verify")     # explicit opt-out:
    assert code == 0 and "rmse" in json.loads(out)                                        # trusts the sidecar


def test_info_reports_the_recorded_hash_unless_asked_to_verify(tiny_native, capsys):
    tamper(tiny_native)
    code, out, _ = run_cli(capsys, "info", tiny_native, "--json")
    assert code == 0 and json.loads(out)["content_hash_verified"] is False
    code, _, err = run_cli(capsys, "info", tiny_native, "--verify")
    assert code == 2
    assert_one_error(err, "info", "content hash mismatch")


def test_load_native_verify_and_content_hash_after_verification(tiny_native):
    recorded = load_native(tiny_native).content_hash
    assert load_native(tiny_native, verify=True).content_hash == recorded
    tamper(tiny_native)
    with pytest.raises(BTFFormatError, match="content hash mismatch"):
        load_native(tiny_native, verify=True)
    btf = load_native(tiny_native)
    with pytest.raises(BTFFormatError):
        verify_content(btf)
    assert btf.content_hash != recorded                  # the cache key is now the data's real hash


def test_experiment_cache_never_keys_on_a_stale_hash(tiny_native, tmp_path):
    """The runner's material loader verifies a path material, so a cached fit keyed on the old hash is unreachable."""
    from btfbench.experiments.config import MaterialSpec
    from btfbench.experiments.runner import load_material

    ctx = types.SimpleNamespace(store=types.SimpleNamespace(records=[], cache=tmp_path / "cache", version="t"))
    spec = MaterialSpec(name="tiny", path=str(tiny_native))
    good = load_material(ctx, spec).content_hash
    tamper(tiny_native)
    with pytest.raises(BTFFormatError, match="content hash mismatch"):
        load_material(ctx, spec)
    assert ctx.store.records[0]["data_hash"] == good
