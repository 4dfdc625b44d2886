"""The smallest run of the quick config, shared by the runner and step-result tests (run twice: cold, then cached)."""

import json

import pytest

from btfbench.experiments.runner import run

# Small enough for the default suite; same code paths as `btfbench run quick`.
OVERRIDES = {
    "stability": {"texels": 4, "noise": [0.0, 0.03], "models": ["ptm", "klobe(lobes=2)"]},
    "renders": {"size": 32, "frames": 1},
    "real_data": {"max_size": 6, "models": [{"id": "ptm"}, {"id": "pca", "components": 4}]},
    "synthesis": {"sample": 8, "size": 16},
    "image_eval": {"size": 16, "frames": 2},
    "rate_distortion": {"materials": ["corduroy"], "frames": 2, "size": 16,
                        "knobs": {"klobe": {"lobes": [1, 2], "select": ["fixed"]}, "pca": {"components": [2, 4]},
                                  "lafortune": {"lobes": [1]}}},
}

# The paper's three models, one more klobe and a PCA (the slow test runs every model of quick.toml).
MODELS = ["lafortune(lobes=2)", "ptm", "klobe(lobes=1)", "klobe(lobes=2)", "pca(components=4)", "raw"]


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """``(out, first_ctx, first_records, second_ctx, second_records)`` of two runs into one folder."""
    out = tmp_path_factory.mktemp("quick")
    first = run("quick", out=out, materials_override={"texels": 8}, overrides=OVERRIDES, models_filter=MODELS)
    first_records = [json.loads(x) for x in (out / "records.jsonl").read_text().splitlines()]
    second = run("quick", out=out, materials_override={"texels": 8}, overrides=OVERRIDES, models_filter=MODELS)
    second_records = [json.loads(x) for x in (out / "records.jsonl").read_text().splitlines()]
    return out, first, first_records, second, second_records
