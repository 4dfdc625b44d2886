"""The spec of ``klobe`` (:mod:`btfbench.models.klobe`): read without importing the model."""

from __future__ import annotations

from btfbench.models.spec import PRECISIONS, ModelSpec, Option

__all__ = ["SPEC", "LM_DEFAULTS", "PEAK_MAX", "PEAK_REFERENCES", "CV_FOLDS", "SELECTIONS", "N_MIN"]

#: Smallest lobe exponent.
N_MIN = 0.25
#: Largest value of a lobe at its ``peak_reference``, relative to the field's largest fitted sample.
PEAK_MAX = 1.1
#: Where ``peak_max`` bounds a lobe: half the mean light spacing off its axis, or on it.
PEAK_REFERENCES = ("half_spacing", "axis")
#: ``select="cv"``: folds of the fitted lights.
CV_FOLDS = 4
SELECTIONS = ("fixed", "cv")
#: klobe's LM preferences (``KLobe.lm_defaults``): the batched backend, a relative tolerance of 1e-4 on the loss,
#: light damping, the lanes refilled on the device.
LM_DEFAULTS = {"solver": "batched", "tol": 1e-4, "damping": 1e-4, "refill": "device"}

SPEC = ModelSpec(
    id="klobe",
    precisions=PRECISIONS,  # f32, f16 and u8 (btfbench.gpu.storage)
    log_storage={"lobes": (3,)},  # the lobe exponents n: log2 at u8
    summary="sum of k cosine-power lobes per reflectance field and texel (the paper's model)",
    citation=("J. Meseth, G. Mueller, R. Klein, 'Preserving Realism in Real-Time Rendering of "
              "Bidirectional Texture Functions', OpenSG Symposium 2003, eq. 1"),
    class_path="btfbench.models.klobe:KLobe",
    per_view=True,
    layout="lobes [k, 4]: (a, b, c, n) per lobe, per view and texel",
    options=(
        Option("lobes", "int", 2, "lobes k (with select = cv, the most per field)", range=(1, 4), knob=True, sweep=(1, 4),
               flag=True),
        Option("peak_max", "float", PEAK_MAX, "largest lobe value at peak_reference, relative to the field's "
               "largest fitted sample", positive=True),
        Option("peak_reference", "str", "half_spacing", "where peak_max bounds a lobe", choices=PEAK_REFERENCES),
        Option("exponent_max", "float", None, "largest lobe exponent (null: from the fitted lights' spacing)",
               range=(N_MIN, None), nullable=True),
        # cv by default: with fixed k, more lobes can lose held-out accuracy against k = 1 on real captures; the
        # paper's configs state select = "fixed".  Labels name fixed k as before (klobe(lobes=2)) and show cv.
        Option("select", "str", "cv", "cv: per field the k <= lobes chosen by cross-validation on the fitted "
               "lights; fixed: k lobes everywhere (the paper's model)", choices=SELECTIONS, knob=True,
               sweep=SELECTIONS, flag=True, label_omits=("fixed",)),
        Option("folds", "int", CV_FOLDS, "cross-validation folds of the fitted lights (select = cv)", range=(2, 20)),
    ),
    lm_defaults=LM_DEFAULTS,
)
