"""Result files of the image-space evaluation, and the folder ``btfbench evaluate --out`` writes.

A **result file** is one JSON object per (data content hash, model with its options, protocol version)::

    {"format": "btfbench-eval-result", "version": 1, "protocol": "btfbench-eval/1",
     "data":    {"name", "hash", "shape": [V, L, H, W], "truth": "synthetic" | "measured", "hdr": bool},
     "model":   {"id", "label", "options", "fit_data_hash"},
     "frames":  {"count", "size", "scenes", "exposure", "device", "frames": [Frame.to_json(), ...]},
     "metrics": {METRIC: {"mean", "worst", "worst_frame"}, ...},
     "per_frame": [{"frame", "scene", "view_theta", ..., METRIC: value, ...}, ...],
     "bytes_per_texel", "fit_time_s", "frame_time_s",
     "versions": {"btfbench": code_version(), "python", "numpy", "flip_evaluator", "scikit-image",
                  "colour-science", "moderngl", "gl_renderer"}}

Non-finite values (a PSNR of identical frames, an HDR-FLIP of LDR data) are ``null``.  :func:`load_result`
reads one back and refuses another format or protocol version with one line.

The ``--out`` folder (:func:`save_evaluation`)::

    .btfbench-output.json            btfbench's output marker (kind "evaluation")
    frames.json                      protocol, data, exposure, device, every frame (scene, directions, size,
                                     tiling, filter, camera distance and field of view)
    metrics.csv, metrics.json        one row per (model, frame)
    summary.csv, summary.json        one row per model (mean and worst frame of each metric)
    results/<model>.json             the result file of each model
    frames/frame<NN>-truth.npy|.png  the truth, float32 linear [S, S, 3] and 8-bit sRGB (tone-mapped)
    frames/frame<NN>-mask.png        the covered pixels
    frames/frame<NN>-<model>.npy|.png              each model's render
    frames/frame<NN>-<model>-flip.npy|.png         its LDR-FLIP map, float32 [S, S] and magma-coloured
"""

from __future__ import annotations

import json
import platform
import re
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
from PIL import Image

from btfbench.data.errors import BTFFormatError
from btfbench.data.files import atomic_folder, json_safe, write_marker
from btfbench.data.provenance import code_version
from btfbench.experiments.imageeval.metrics import METRICS
from btfbench.experiments.imageeval.protocol import PROTOCOL, tone_map
from btfbench.gpu.context import get_context

# matplotlib is imported inside _magma, which colours the error maps: reading and merging result files loads none.

__all__ = ["RESULT_FORMAT", "RESULT_VERSION", "result_record", "load_result", "save_evaluation", "versions",
           "result_name", "slug", "read_record", "OUTPUT_KIND"]

RESULT_FORMAT = "btfbench-eval-result"
#: The kind of btfbench output an ``--out`` folder is (its marker, so that ``--force`` may replace it).
OUTPUT_KIND = "evaluation"
RESULT_VERSION = 1


def versions(device: str | None = None) -> dict:
    """btfbench's code version and the versions of the libraries the evaluation ran on."""
    out = {"btfbench": code_version(), "python": platform.python_version()}
    for dist in ("numpy", "flip-evaluator", "scikit-image", "colour-science", "moderngl"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = None
    if device == "gl":
        try:
            out["gl_renderer"] = get_context().info.get("GL_RENDERER")
        except Exception:  # the context is optional information here, never a reason to fail
            out["gl_renderer"] = None
    return out


def slug(text: str) -> str:
    """``text`` as a file-name part: runs of characters other than letters, digits, ``.``, ``_``, ``-``, ``=``
    become ``_``."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text).strip("_") or "model"


def result_record(result, label: str) -> dict:
    """The result file's object for model ``label`` of an
    :class:`~btfbench.experiments.imageeval.evaluate.EvaluationResult`."""
    sub = result.per_frame[result.per_frame.model == label]
    info = result.models[label]
    metrics = {}
    for m in METRICS:
        col = sub[m].astype(float)
        if col.notna().any():
            worst_idx = col.idxmin() if m in ("ssim", "psnr") else col.idxmax()
            metrics[m] = {"mean": float(col.mean()), "worst": float(col[worst_idx]),
                          "worst_frame": int(sub.loc[worst_idx, "frame"])}
        else:
            metrics[m] = {"mean": None, "worst": None, "worst_frame": None}
    frames = result.frames
    camera = frames[0].camera if frames else None
    record = {
        "format": RESULT_FORMAT, "version": RESULT_VERSION, "protocol": result.info["protocol"],
        "data": dict(result.info["data"]),
        "model": {"id": info["model"], "label": label, "options": info["options"],
                  "fit_data_hash": info["fit_data_hash"]},
        "frames": {"count": len(frames), "size": result.info["size"],
                   "scenes": sorted({f.scene for f in frames}), "exposure": result.info["exposure"],
                   "device": result.info["device"],
                   "camera": None if camera is None else {"distance": camera.distance, "fov": camera.fov},
                   "frames": [f.to_json() for f in frames]},
        "metrics": metrics,
        "per_frame": sub.drop(columns=["model"]).to_dict(orient="records"),
        "bytes_per_texel": info["bytes_per_texel"], "fit_time_s": info["fit_time_s"],
        "frame_time_s": info["frame_time_s"],
        "versions": versions(result.info["device"]),
    }
    return json_safe(record)


def result_name(record: dict) -> str:
    """``<data hash 12>-<model label>-<protocol>.json``, a file name that says what the result holds."""
    digest = record["data"]["hash"].split(":")[-1][:12]
    return f"{digest}-{slug(record['model']['label'])}-{slug(record['protocol'])}.json"


def read_record(path) -> dict:
    """The JSON object of a result file of any protocol version (``BTFFormatError`` for anything else)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such result file")
    try:
        record = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BTFFormatError(p, f"not a JSON result file ({exc})") from None
    if not isinstance(record, dict) or record.get("format") != RESULT_FORMAT:
        raise BTFFormatError(p, f"not a {RESULT_FORMAT} file")
    return record


def load_result(path) -> dict:
    """Read a result file; ``BTFFormatError(path, problem)`` for anything that is not a result of
    :data:`~btfbench.experiments.imageeval.protocol.PROTOCOL` (another protocol version included)."""
    p = Path(path)
    record = read_record(p)
    if record.get("protocol") != PROTOCOL:
        raise BTFFormatError(p, f"a result of protocol {record.get('protocol')!r}; this btfbench evaluates and "
                                f"compares {PROTOCOL} only")
    for key in ("data", "model", "metrics"):
        if not isinstance(record.get(key), dict):
            raise BTFFormatError(p, f"result file without its {key!r} object")
    if not isinstance(record["data"].get("hash"), str) or not isinstance(record["model"].get("label"), str):
        raise BTFFormatError(p, "result file without a data hash or a model label")
    return record


def _png(rgb_srgb, path) -> None:
    arr = np.round(np.clip(np.asarray(rgb_srgb, np.float64), 0, 1) * 255.0).astype(np.uint8)
    Image.fromarray(arr).save(path, format="PNG")


def _magma(error) -> np.ndarray:
    from matplotlib import colormaps

    return colormaps["magma"](np.clip(np.asarray(error, np.float64), 0, 1))[..., :3]


def _npy(array, path) -> None:
    with open(path, "wb") as fh:
        np.save(fh, np.asarray(array, np.float32))


def save_evaluation(result, out, overwrite: bool = False) -> Path:
    """Write the ``--out`` folder of ``result`` (layout in the module docstring), atomically: the folder
    appears complete or not at all.  Returns its path."""
    names = {label: slug(label) for label in result.labels}
    if len(set(names.values())) != len(names):
        raise ValueError(f"model labels {sorted(names)} give the same file names; pass distinct labels")
    with atomic_folder(out, overwrite=overwrite) as tmp:
        tmp = Path(tmp)
        write_marker(tmp, OUTPUT_KIND, protocol=result.info["protocol"])
        frames_dir = tmp / "frames"
        frames_dir.mkdir()
        (tmp / "results").mkdir()
        camera = result.frames[0].camera if result.frames else None
        header = dict(result.info, frames_list=[f.to_json() for f in result.frames],
                      camera=None if camera is None else {"distance": camera.distance, "fov": camera.fov},
                      models=result.models)
        (tmp / "frames.json").write_text(json.dumps(json_safe(header), indent=1), encoding="utf-8")
        result.per_frame.to_csv(tmp / "metrics.csv", index=False)
        (tmp / "metrics.json").write_text(json.dumps(json_safe(result.per_frame.to_dict(orient="records")), indent=1),
                                          encoding="utf-8")
        result.summary.to_csv(tmp / "summary.csv", index=False)
        (tmp / "summary.json").write_text(json.dumps(json_safe(result.summary.to_dict(orient="records")), indent=1),
                                          encoding="utf-8")
        for record in result.records():
            (tmp / "results" / result_name(record)).write_text(json.dumps(record, indent=1), encoding="utf-8")
        exposure = result.info["exposure"]
        for f, truth, mask in zip(result.frames, result.truth, result.masks):
            stem = f"frame{f.index:02d}"
            _npy(truth, frames_dir / f"{stem}-truth.npy")
            _png(tone_map(truth, exposure), frames_dir / f"{stem}-truth.png")
            _png(np.repeat(mask[..., None], 3, -1).astype(np.float64), frames_dir / f"{stem}-mask.png")
            for label in result.labels:
                rgb, error = result.renders[label][f.index], result.flip_maps[label][f.index]
                _npy(rgb, frames_dir / f"{stem}-{names[label]}.npy")
                _png(tone_map(rgb, exposure), frames_dir / f"{stem}-{names[label]}.png")
                _npy(error, frames_dir / f"{stem}-{names[label]}-flip.npy")
                _png(_magma(error), frames_dir / f"{stem}-{names[label]}-flip.png")
    return Path(out)
