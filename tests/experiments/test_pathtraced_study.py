"""The report section on path-traced materials: ratios per material, the paper's ranges, left out without one."""

from __future__ import annotations

from types import SimpleNamespace

import pandas as pd

from btfbench.experiments.pathtraced_study import pathtraced_section, ratio_table


def _ctx(traced: bool, captured: bool = False):
    errors = {"corduroy": (0.06, 0.03, 0.012), "yarn_twill": (0.065, 0.025, 0.015)}
    if captured:
        errors["yarn_twill_measured"] = (0.0604, 0.0338, 0.0291)
    rows = [{"material": m, "model": model, "mean_abs_luminance_error": e}
            for m, es in errors.items()
            for model, e in zip(("lafortune(lobes=2)", "ptm", "klobe(lobes=2)"), es)]
    meta = {"pathtrace": {"variant": "llvm_ad_rgb", "spp": 64}} if traced else {}
    materials = {"corduroy": SimpleNamespace(meta={}), "yarn_twill": SimpleNamespace(meta=meta)}
    if captured:
        capture = {"registration_px": 0.75, "registration_per": "image", "seed": 0}
        materials["yarn_twill_measured"] = SimpleNamespace(meta={**meta, "measured": capture})
    return SimpleNamespace(results=SimpleNamespace(table1=SimpleNamespace(entries=pd.DataFrame(rows))),
                           materials=materials)


def test_section_gives_the_ratios_and_the_paper_ranges():
    df = ratio_table(_ctx(True)).set_index("material")
    assert abs(df.loc["yarn_twill", "klobe/PTM"] - 0.6) < 1e-12 and abs(df.loc["corduroy", "klobe/PTM"] - 0.4) < 1e-12
    assert abs(df.loc["yarn_twill", "Lafortune/PTM"] - 2.6) < 1e-12
    assert df.loc["yarn_twill", "kind"] == "path traced" and df.loc["yarn_twill", "spp"] == "64"
    text = pathtraced_section(_ctx(True))
    # The paper's Table 1: k-lobe/PTM 0.64 (knitted_wool) .. 0.88 (proposte), Lafortune/PTM 1.58 .. 1.89.
    assert text.startswith("## Path-traced materials") and "k-lobe/PTM 0.64-0.88" in text
    assert "**path traced.** k-lobe/PTM 0.60-0.60 (0 of 1 in the paper's range)" in text
    assert "both ratios in the paper's ranges: 0 of 1" in text and "measured-like" not in text


def test_a_measured_like_capture_of_a_path_traced_material_is_its_own_kind():
    df = ratio_table(_ctx(True, captured=True)).set_index("material")
    assert df.loc["yarn_twill_measured", "kind"] == "path traced, measured-like capture"
    assert df.loc["yarn_twill_measured", "misregistration"] == "up to 0.75 texel per image"
    assert df.loc["yarn_twill", "misregistration"] == "" and df.loc["corduroy", "misregistration"] == ""
    text = pathtraced_section(_ctx(True, captured=True))
    # 0.0291 / 0.0338 = 0.861 and 0.0604 / 0.0338 = 1.787: both inside the paper's ranges.
    assert ("**path traced, measured-like capture.** k-lobe/PTM 0.86-0.86 (1 of 1 in the paper's range), "
            "Lafortune/PTM 1.79-1.79 (1 of 1 in its range); both ratios in the paper's ranges: 1 of 1.") in text
    assert "pulls both ratios towards 1" in text and "(yarn_twill_measured: up to 0.75 texel per image)" in text


def test_section_left_out_without_a_path_traced_material():
    assert pathtraced_section(_ctx(False)) == ""
    assert ratio_table(_ctx(False)) is None
