"""A bounded fuzz pass (hypothesis) over the header parsing of ``.ptm`` files and RTI ``.lp`` light lists:
whatever the bytes, the loaders raise :class:`BTFFormatError` (or succeed), never anything else."""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from btfbench.data.errors import BTFFormatError

FUZZ = settings(max_examples=50, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

_FORMATS = ["PTM_FORMAT_RGB", "PTM_FORMAT_LRGB", "PTM_FORMAT_JPEG_RGB", "PTM_FORMAT_JPEG_LRGB", "PTM_FORMAT_X"]
_NUMBER = st.one_of(st.integers(-2**70, 2**70).map(str), st.floats(allow_nan=True).map(repr),
                    st.sampled_from(["", "x", "1e999", "-0", "00", "4", "2"]))


@FUZZ
@given(fmt=st.sampled_from(_FORMATS), fields=st.lists(_NUMBER, min_size=0, max_size=16),
       tail=st.binary(max_size=256), version=st.sampled_from(["PTM_1.2", "PTM_1.1", "XX"]))
def test_ptm_header_parsing(fmt, fields, tail, version):
    from btfbench.data.io.ptm import read_ptm

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "f.ptm"
        f.write_bytes(f"{version}\n{fmt}\n".encode() + " ".join(fields).encode() + b"\n" + tail)
        try:
            read_ptm(f)
        except BTFFormatError:
            pass


_LP_LINE = st.one_of(
    st.tuples(st.sampled_from(["a.png", "b.png", "../a.png", "/abs/a.png", "C:\\cap\\a.png", "sub/../a.png", "a b.png"]),
              _NUMBER, _NUMBER, _NUMBER).map(" ".join),
    st.text(max_size=40))


@FUZZ
@given(header=_NUMBER, lines=st.lists(_LP_LINE, max_size=6))
def test_lp_parsing(header, lines):
    from PIL import Image

    from btfbench.data.io.rti import read_lp

    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "cap"
        folder.mkdir()
        Image.new("RGB", (2, 2)).save(folder / "a.png")
        Image.new("RGB", (2, 2)).save(folder / "b.png")
        (folder / "dirs.lp").write_text("\n".join([header, *lines]) + "\n", encoding="utf-8", errors="replace")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")                           # RTIWarning: recoverable quirks
            try:
                result = read_lp(folder)
            except BTFFormatError:
                return
        for f in result.files:                                        # never a file outside the capture
            assert f.resolve().parent == folder.resolve()
