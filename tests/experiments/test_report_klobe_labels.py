"""Table 1's findings read klobe's lobe count from the paper's fixed-k labels only (``klobe(lobes=K)``); a
per-field choice (``klobe(lobes=K,select=cv)``, the default) is listed with the models but is no lobe count."""

from __future__ import annotations

import pandas as pd

from btfbench.experiments.report import _table1_findings
from btfbench.experiments.step_results import Table1Result


def test_findings_take_the_lobe_count_from_fixed_k_labels_only():
    models = {"lafortune(lobes=2)": 0.12, "ptm": 0.06, "klobe(lobes=1)": 0.05, "klobe(lobes=2)": 0.04,
              "klobe(lobes=2,select=cv)": 0.045, "klobe(lobes=3,folds=5,select=cv)": 0.03}
    entries = pd.DataFrame({"material": "corduroy", "model": list(models),
                            "mean_abs_luminance_error": list(models.values())})
    text = _table1_findings(Table1Result(entries=entries, paper_layout=entries, all=entries, markdown=""))[0]
    assert "klobe error by lobe count: k=1: 0.0500, k=2: 0.0400 (never worse with more lobes)." in text
    assert "klobe < PTM < Lafortune holds" in text
