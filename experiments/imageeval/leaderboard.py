"""Leaderboards merged from result files: one table per dataset, sorted by FLIP.

Result files (:mod:`btfbench.experiments.imageeval.results`) from any number of runs or machines are merged;
a table holds the results of one dataset (data name and shape: views, lights, texels) of one content hash under
one protocol version, and
:func:`leaderboard_tables` refuses, with one line naming two files that disagree, to put results of different
protocol versions or different data hashes in one table.  Rows are sorted by mean FLIP (best first), one row
per result file.
"""

from __future__ import annotations

from html import escape
from pathlib import Path

from btfbench.experiments.imageeval.results import load_result, read_record

__all__ = ["COLUMNS", "result_files", "read_results", "leaderboard_tables", "render_markdown", "render_html"]

#: (column title, how the value is read from a result record, number format).
COLUMNS = (
    ("model", lambda r: r["model"]["label"], "{}"),
    ("FLIP mean", lambda r: r["metrics"]["flip"]["mean"], "{:.4f}"),
    ("FLIP worst", lambda r: r["metrics"]["flip"]["worst"], "{:.4f}"),
    ("worst frame", lambda r: r["metrics"]["flip"]["worst_frame"], "{}"),
    ("HDR-FLIP", lambda r: r["metrics"].get("flip_hdr", {}).get("mean"), "{:.4f}"),
    ("SSIM", lambda r: r["metrics"]["ssim"]["mean"], "{:.4f}"),
    ("PSNR dB", lambda r: r["metrics"]["psnr"]["mean"], "{:.2f}"),
    ("mean abs dY", lambda r: r["metrics"]["abs_dy"]["mean"], "{:.4f}"),
    ("Delta E 2000", lambda r: r["metrics"]["delta_e2000"]["mean"], "{:.3f}"),
    ("bytes/texel", lambda r: r.get("bytes_per_texel"), "{:.1f}"),
    ("fit s", lambda r: r.get("fit_time_s"), "{:.2f}"),
    ("frame ms", lambda r: None if r.get("frame_time_s") is None else 1000.0 * r["frame_time_s"], "{:.2f}"),
    ("device", lambda r: r.get("frames", {}).get("device"), "{}"),
)


def result_files(paths) -> list[Path]:
    """The result files named by ``paths``: files as given, folders by their ``results/*.json`` (an
    ``evaluate --out`` folder) or their own ``*.json``.  ``FileNotFoundError`` for a missing path or a folder
    without any."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted((p / "results").glob("*.json")) if (p / "results").is_dir() else sorted(p.glob("*.json"))
            if not found:
                raise FileNotFoundError(f"{p}: a folder without result files (*.json, or results/*.json)")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such result file")
    return out


def read_results(paths) -> list[tuple[Path, dict]]:
    """``[(path, record)]`` of every result file of ``paths`` (:func:`result_files`), checked: results of
    different protocol versions refuse to merge (``ValueError`` naming two of them), a result of another
    protocol than :data:`~btfbench.experiments.imageeval.protocol.PROTOCOL` is refused (``BTFFormatError``)."""
    files = result_files(paths)
    protocols = {}
    for f in files:
        protocols.setdefault(read_record(f).get("protocol"), f)
    if len(protocols) > 1:
        (pa, fa), (pb, fb) = list(protocols.items())[:2]
        raise ValueError(f"cannot merge results of different protocol versions: {fa} is {pa!r}, {fb} is {pb!r}")
    return [(f, load_result(f)) for f in files]


def leaderboard_tables(records) -> list[dict]:
    """One table per dataset from ``[(path, record)]``: ``[{"dataset", "hash", "protocol", "frames", "size",
    "truth", "rows": [[cell, ...], ...], "columns": [title, ...]}]`` sorted by dataset name, rows by mean FLIP.

    Raises ``ValueError`` naming two files when one dataset's results carry different data hashes, protocols
    or kinds of truth (``synthetic``, ``pathtraced``, ``measured``).
    """
    groups: dict[str, list] = {}
    for path, r in records:
        groups.setdefault(_dataset(r), []).append((path, r))
    tables = []
    for name in sorted(groups):
        items = groups[name]
        first_path, first = items[0]
        for path, r in items[1:]:
            if r["protocol"] != first["protocol"]:
                raise ValueError(f"dataset {name!r}: {first_path} is protocol {first['protocol']}, {path} is "
                                 f"{r['protocol']}; one table holds one protocol version")
            if r["data"]["hash"] != first["data"]["hash"]:
                raise ValueError(f"dataset {name!r}: {first_path} and {path} evaluated different data (hashes "
                                 f"{first['data']['hash'][:19]}... and {r['data']['hash'][:19]}...); one table "
                                 f"holds one data hash")
            if r["data"].get("truth") != first["data"].get("truth"):
                raise ValueError(f"dataset {name!r}: {first_path} has {first['data'].get('truth')} truth, {path} "
                                 f"has {r['data'].get('truth')} truth; one table holds one kind of truth")
        rows = [[_cell(get(r), fmt) for _title, get, fmt in COLUMNS] for _p, r in sorted(items, key=_by_flip)]
        frames = first.get("frames", {})
        tables.append({"dataset": name, "hash": first["data"]["hash"], "protocol": first["protocol"],
                       "truth": first["data"].get("truth"), "frames": frames.get("count"), "size": frames.get("size"),
                       "columns": [c[0] for c in COLUMNS], "rows": rows})
    return tables


def _dataset(record: dict) -> str:
    """A dataset's table title: its name and shape, ``corduroy [81 x 81 x 64 x 64]`` (views, lights, texels)."""
    data = record["data"]
    shape = data.get("shape")
    name = data.get("name") or data["hash"].split(":")[-1][:12]
    return f"{name} [{' x '.join(str(s) for s in shape)}]" if isinstance(shape, list) and shape else name


def _by_flip(item) -> tuple:
    """Sort key of a ``(path, record)``: mean FLIP ascending, results without one last."""
    flip = item[1]["metrics"]["flip"]["mean"]
    return (flip is None, flip or 0.0)


def _cell(value, fmt: str) -> str:
    if value is None:
        return "-"
    try:
        return fmt.format(value)
    except (ValueError, TypeError):
        return str(value)


def _caption(t: dict) -> str:
    return (f"{t['protocol']}, data hash {t['hash'][:19]}..., {t['truth']} truth, {t['frames']} frames of "
            f"{t['size']} x {t['size']} pixels; sorted by mean FLIP (lower is better)")


def render_markdown(tables) -> str:
    """The tables as Markdown, one section per dataset."""
    lines = ["# Image-space leaderboard", ""]
    for t in tables:
        lines += [f"## {t['dataset']}", "", _caption(t), "",
                  "| " + " | ".join(t["columns"]) + " |",
                  "|" + "|".join("---" if i == 0 else "---:" for i in range(len(t["columns"]))) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in t["rows"]]
        lines.append("")
    return "\n".join(lines)


def render_html(tables) -> str:
    """The tables as one self-contained HTML page."""
    parts = ["<!DOCTYPE html>", "<html><head><meta charset=\"utf-8\"><title>btfbench leaderboard</title>",
             "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}td:first-child,th:first-child"
             "{text-align:left}</style></head><body>", "<h1>Image-space leaderboard</h1>"]
    for t in tables:
        parts.append(f"<h2>{escape(t['dataset'])}</h2><p>{escape(_caption(t))}</p><table>")
        parts.append("<tr>" + "".join(f"<th>{escape(c)}</th>" for c in t["columns"]) + "</tr>")
        for row in t["rows"]:
            parts.append("<tr>" + "".join(f"<td>{escape(c)}</td>" for c in row) + "</tr>")
        parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"

