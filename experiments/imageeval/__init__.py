"""Image-space evaluation: rendered frames at directions never measured, scored against the truth.

The protocol (:data:`PROTOCOL`, ``btfbench-eval/1``; reference page ``docs/reference/evaluation.md``):

* :mod:`~btfbench.experiments.imageeval.protocol`: the frames (:func:`frame_set`, :func:`measured_frame_set`),
  the held-out split of measured data, the tone mapping;
* :mod:`~btfbench.experiments.imageeval.truth`: the truth frames (the generator per pixel, or a held-out
  measured image);
* :mod:`~btfbench.experiments.imageeval.metrics`: FLIP, SSIM, PSNR, mean |dY|, Delta E 2000 per frame;
* :mod:`~btfbench.experiments.imageeval.evaluate`: :func:`evaluate`, the one call;
* :mod:`~btfbench.experiments.imageeval.results`: result files and the ``--out`` folder;
* :mod:`~btfbench.experiments.imageeval.leaderboard`: tables merged from result files.
"""

from btfbench.experiments.imageeval.evaluate import (EvaluationResult, check_fit, evaluate, fit_for_protocol,
                                                     frames_of, model_label, split_record, training_data)
from btfbench.experiments.imageeval.metrics import METRICS, frame_metrics
from btfbench.experiments.imageeval.protocol import (PROTOCOL, Frame, exposure_of, frame_set, heldout_split,
                                                     measured_frame_set, tone_map)
from btfbench.experiments.imageeval.results import load_result, result_record, save_evaluation

__all__ = ["PROTOCOL", "Frame", "frame_set", "measured_frame_set", "heldout_split", "exposure_of", "tone_map",
           "METRICS", "frame_metrics", "EvaluationResult", "evaluate", "check_fit", "fit_for_protocol", "frames_of",
           "model_label", "split_record", "training_data", "load_result", "result_record", "save_evaluation"]
