"""``btfbench run`` on a Dask LocalCluster (127.0.0.1, worker processes): the same tables, records, report and step
cache as a local run of the same tiny config, steps in dependency order, clear errors for an unreachable scheduler
and an output folder or material path the workers do not see.

One 2-worker cluster serves the module (closed at the end); the tiny config (one 8^2 material, ptm and pca, every
section at its smallest) is run once locally and once on the cluster into separate folders.
"""

from __future__ import annotations

import json
import re

import pandas as pd
import pytest

pytest.importorskip("distributed")

from btfbench.cli import main  # noqa: E402
from btfbench.experiments import cluster as dask_steps  # noqa: E402
from btfbench.experiments.runner import SECTION_NEEDS, SECTIONS, run  # noqa: E402
from btfbench.fitting.distributed import connect  # noqa: E402

CONFIG = """
name = "tiny"
description = "one 8x8 material, ptm and pca, every section at its smallest"
table1_models = ["ptm", "pca(components=2)"]

[materials.corduroy]
synthetic = "corduroy"
texels = 8

[[models]]
id = "ptm"

[[models]]
id = "pca"
components = 2

[fit]
max_iter = 20

[renders]
scenes = ["sphere"]
size = 16
frames = 1

[stability]
texels = 4
noise = [0.0, 0.03]
sparse_lights = 27

[real_data]
enabled = false

[synthesis]
sample = 8
size = 16
"""

#: Record fields and table columns that hold wall-clock times and peak memory (the only values allowed to differ).
TIMING = ("seconds", "ms_per_frame", "peak_rss", "peak_gib")

#: Report lines derived from wall-clock times (which models are Pareto-optimal in fit time) or saying where memory
#: was measured (this process, or each step's worker): blanked after their first colon.
TIMING_LINES = ("Pareto-optimal (fit time vs ", "Wall time of every stage ")


def _timing(name: str) -> bool:
    return any(t in name for t in TIMING)


@pytest.fixture(scope="module")
def client():
    from btfbench.cli.jaxcache import enable_compilation_cache

    with connect(workers=2, worker_setup=enable_compilation_cache) as c:
        yield c


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("config") / "tiny.toml"
    path.write_text(CONFIG)
    return path


@pytest.fixture(scope="module")
def runs(config, client, tmp_path_factory):
    """``(local folder, cluster folder, the cluster run's step labels in the order they finished)``."""
    root = tmp_path_factory.mktemp("runs")
    run(config, out=root / "local")
    finished = []
    run(config, out=root / "cluster", client=client, on_step=lambda done, total, label: finished.append(label))
    return root / "local", root / "cluster", finished


def _records(folder):
    return [{k: v for k, v in json.loads(line).items() if not _timing(k)}
            for line in (folder / "records.jsonl").read_text().splitlines()]


def _without_timings(markdown: str, folder) -> list[str]:
    """The lines of a markdown file with the cells of timing columns blanked and the output folder named OUT."""
    lines, columns = [], None
    text = markdown.replace(str(folder), "OUT")
    for line in text.splitlines():
        if line.startswith(TIMING_LINES):
            line = line.split(":", 1)[0] + ":"
        cells = line.split("|")
        if not line.startswith("|"):
            columns = None
        elif columns is None:
            columns = [i for i, c in enumerate(cells) if _timing(c)]
        else:
            cells = ["" if i in columns else c.strip() for i, c in enumerate(cells)]
        lines.append("|".join(cells))
    return lines


def test_cluster_run_writes_the_tables_of_a_local_run(runs):
    local, cluster, _ = runs
    csvs = sorted(p.name for p in local.glob("*.csv"))
    assert "table1.csv" in csvs and "stability_crop.csv" in csvs and "view_holdout.csv" in csvs
    assert sorted(p.name for p in cluster.glob("*.csv")) == csvs
    for name in csvs:
        a, b = pd.read_csv(local / name), pd.read_csv(cluster / name)
        keep = [c for c in a.columns if not _timing(c)]
        pd.testing.assert_frame_equal(a[keep], b[keep], obj=name)
    for name in sorted(p.name for p in local.glob("*.md")):
        assert _without_timings((cluster / name).read_text(), cluster) == \
            _without_timings((local / name).read_text(), local), name
    assert sorted(p.name for p in cluster.glob("*.png")) == sorted(p.name for p in local.glob("*.png"))


def test_cluster_run_writes_the_records_of_a_local_run(runs):
    local, cluster, _ = runs
    a, b = _records(local), _records(cluster)
    assert [r["kind"] for r in a] == [r["kind"] for r in b]
    assert a == b
    assert not any(r["cached"] for r in b if r["kind"] in ("fit", "score", "generate"))


def test_cluster_run_shares_the_step_cache_of_a_local_run(runs):
    """The same cache entries (keys hash data, model, options, code version): a later run finds either's."""
    local, cluster, _ = runs

    def entries(folder):
        cache = folder / "cache"
        return sorted(p.relative_to(cache).as_posix() for p in cache.rglob("*")
                      if p.is_file() and "fits" not in p.relative_to(cache).parts[:1]) + \
            sorted(p.name for p in (cache / "fits").iterdir())

    assert entries(cluster) == entries(local)
    assert not list((cluster / "cache").glob(".worker-probe-*"))


def test_steps_finish_in_dependency_order(runs):
    """Each score after its fit, every section after every fit and score, a section after those it reads."""
    _, _, finished = runs
    models = ["ptm", "pca(components=2)"]
    assert sorted(finished) == sorted(["material corduroy", *[f"{kind} corduroy {m}" for kind in ("fit", "score")
                                                              for m in models], *SECTIONS])
    at = {label: i for i, label in enumerate(finished)}
    for m in models:
        assert at["material corduroy"] < at[f"fit corduroy {m}"] < at[f"score corduroy {m}"]
    last_score = max(at[f"score corduroy {m}"] for m in models)
    for section in SECTIONS:
        assert at[section] > last_score
        for need in SECTION_NEEDS.get(section, ()):
            assert at[section] > at[need], (section, need)


def test_output_folder_the_workers_do_not_see_is_one_clear_error(config, client, tmp_path, monkeypatch):
    """The driver's probe file lands where the workers do not look (as on a cluster whose workers have another
    filesystem under the same path): the run stops before any step, naming the cache folder."""
    elsewhere = tmp_path / "only-on-the-client"
    real_write = dask_steps.atomic_write_text
    monkeypatch.setattr(dask_steps, "atomic_write_text", lambda path, text: real_write(elsewhere / path.name, text))
    out = tmp_path / "out"
    with pytest.raises(FileNotFoundError, match=rf"^{re.escape(str(out / 'cache'))}: worker .* does not see the "
                                                r"run's output folder under this path"):
        run(config, out=out, client=client)
    assert not (out / "records.jsonl").exists() and not list((out / "cache").rglob("*.json"))


def test_material_path_the_workers_do_not_see_is_one_clear_error(client, tmp_path):
    missing = tmp_path / "nowhere.btfn"
    with pytest.raises(FileNotFoundError, match=r"nowhere\.btfn: worker .* does not see this material"):
        dask_steps.check_workers(client, tmp_path, [missing])


def test_unreachable_scheduler_exits_with_one_line(config, tmp_path, capsys):
    code = main(["run", str(config), "--scheduler", "tcp://127.0.0.1:9", "--out", str(tmp_path / "out")])
    assert code == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in err[0], err


def test_workers_running_other_code_are_one_clear_error(client, tmp_path):
    with pytest.raises(ValueError, match=r"runs btfbench \S+, this process other-version: every worker must run "
                                         r"the same code"):
        dask_steps.check_workers(client, tmp_path, version="other-version")
