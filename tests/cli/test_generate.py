"""``btfbench generate --measured``: the measured-like capture from the command line, its options checked first."""

from __future__ import annotations

import re

import numpy as np
import pytest

from btfbench.cli import main
from btfbench.data.io import load_native
from btfbench.data.io.images import decode_lut
from btfbench.data.synthetic import generate
from btfbench.data.synthetic.measured import MeasuredSettings


def _run(capsys, *argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    return (code,) + capsys.readouterr()


def test_measured_capture_written(tmp_path, capsys):
    out = tmp_path / "m.btfn"
    code, stdout, err = _run(capsys, "generate", "knitted_wool", "-o", out, "--texels", "8", "--quiet", "--seed", "2",
                             "--measured", "--jpeg-quality", "90", "--registration-px", "0.25")
    assert code == 0, err
    assert "knitted_wool-measured" in stdout
    btf = load_native(out)
    assert btf.meta["measured"]["jpeg_quality"] == 90 and btf.meta["measured"]["registration_px"] == 0.25
    assert btf.meta["measured"]["photons"] == MeasuredSettings().photons  # defaults for the rest
    assert np.isin(np.asarray(btf.data), decode_lut(8)).all()
    assert np.linalg.norm(btf.truth["registration_shift_px"], axis=1).max() <= 0.25
    same = generate("knitted_wool", texels=8, seed=2,
                    measured=MeasuredSettings(jpeg_quality=90, registration_px=0.25))
    np.testing.assert_array_equal(np.asarray(btf.data), same.data)  # seeded by --seed
    clean = generate("knitted_wool", texels=8, seed=2)
    assert not np.array_equal(clean.data, same.data)


@pytest.mark.parametrize("argv, fragment", [
    (["--photons", "5"], "--photons needs --measured"),
    (["--jpeg-quality", "80", "--exposure", "2"], "--exposure, --jpeg-quality need --measured"),
    (["--measured", "--jpeg-quality", "101"], "--jpeg-quality: 101 lies outside [0, 100]"),
    (["--measured", "--registration-px", "-0.1"], "--registration-px: -0.1 lies outside"),
    (["--measured", "--exposure", "nan"], "--exposure: must be finite"),
    (["--measured", "--registration-per", "pixel"], "--registration-per: 'pixel' is not one of"),
    (["--measured", "--jpeg-subsampling", "4:1:1"], "--jpeg-subsampling"),
])
def test_bad_measured_options_are_one_error_before_any_work(tmp_path, capsys, argv, fragment):
    out = tmp_path / "m.btfn"
    code, _, err = _run(capsys, "generate", "corduroy", "-o", out, "--texels", "8", "--quiet", *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("btfbench generate: error: ") and fragment in lines[0], err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_help_quotes_the_settings_defaults():
    from btfbench.cli.generate import MEASURED_FLAGS

    defaults = MeasuredSettings().to_json()
    assert {f[2:].replace("-", "_") for f in MEASURED_FLAGS} == set(defaults)
    for flag, (_, help_text) in MEASURED_FLAGS.items():
        quoted = re.search(r"\(default ([^)]+)\)", help_text).group(1)
        value = defaults[flag[2:].replace("-", "_")]
        assert (quoted == value) if isinstance(value, str) else float(quoted) == value, flag
