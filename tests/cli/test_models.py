"""``btfbench models``: every model with its knobs, options, precisions and citation, as text and JSON, without
importing jax; and ``btfbench fit`` checking model options against the spec before any work."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from btfbench.cli import main
from btfbench.models.spec import BUILTIN

_PROBE = """
import json, sys
import btfbench.cli as cli
code = cli.main({argv!r})
print("@@" + json.dumps({{"code": code, "jax": sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib"))}}))
"""


def _probe(argv):
    proc = subprocess.run([sys.executable, "-c", _PROBE.format(argv=argv)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    out, _, tail = proc.stdout.rpartition("@@")
    return json.loads(tail), out


def test_models_lists_every_model_without_jax():
    result, out = _probe(["models"])
    assert result == {"code": 0, "jax": []}
    for model_id in BUILTIN:
        assert f"\n{model_id}: " in "\n" + out
    assert "knobs:      lobes 1..4, select fixed|cv" in out
    assert "knobs:      components 1..32" in out
    assert "knobs:      latent 1..32, hidden 4..128, layers 1..4" in out
    assert "precisions: f32, f16" in out and "Polynomial Texture Maps" in out
    assert "lobes           int   default 2              an integer in 1..4" in out


def test_models_json_without_jax():
    result, out = _probe(["models", "--json"])
    assert result == {"code": 0, "jax": []}
    specs = {s["id"]: s for s in json.loads(out)}
    assert set(BUILTIN) <= set(specs)
    klobe = specs["klobe"]
    assert klobe["knobs"] == ["lobes", "select"] and klobe["per_view"] is True
    lobes = next(o for o in klobe["options"] if o["name"] == "lobes")
    assert lobes["range"] == [1, 4] and lobes["sweep"] == [1, 4] and lobes["default"] == 2
    assert klobe["precisions"] == ["f32", "f16", "u8"] and klobe["shader"].endswith("gpu/shaders/models/klobe.glsl")
    assert klobe["lm_defaults"]["solver"] == "batched"


def test_models_by_id_and_unknown_id(capsys):
    assert main(["models", "ptm"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ptm: ") and "klobe" not in out and "knobs:      order 1..4" in out
    assert main(["models", "raw"]) == 0
    assert "options:    none" in capsys.readouterr().out
    assert main(["models", "nonesuch"]) == 2
    assert "unknown model 'nonesuch'" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--model", "klobe", "--model-option", "lobes=2.5"], "klobe lobes must be an integer in 1..4, got 2.5"),
    (["--model", "klobe", "--lobes", "7"], "klobe lobes must be an integer in 1..4, got 7"),
    (["--model", "lafortune", "--lobes", "0"], "lafortune lobes must be an integer in 1..7, got 0"),
    (["--model", "klobe", "--model-option", "lobs=2"], "klobe has no option 'lobs' (its options: lobes (an integer "
                                                       "in 1..4)"),
    (["--model", "pca", "--components", "0"], "pca components must be an integer >= 1, got 0"),
    (["--model", "neural", "--hidden", "-3"], "neural hidden must be an integer >= 1, got -3"),
    (["--model", "pca", "--lobes", "2"], "model 'pca' takes no --lobes (its options: components (an integer >= 1))"),
])
def test_fit_checks_model_options_against_the_spec_first(tmp_path, capsys, argv, message):
    """One line naming the model, the option and its range, before the data is even opened."""
    data = tmp_path / "missing-is-not-read.btfn"
    data.mkdir()  # exists, but is no store: the option error must come first
    assert main(["fit", str(data), *argv, "-o", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.count("error:") == 1
    assert not (tmp_path / "f").exists()
