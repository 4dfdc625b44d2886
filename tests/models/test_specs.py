"""Model specs (:mod:`btfbench.models.spec`): every built-in spec agrees with its class, options are checked
with one line naming the model, the option and what it allows, and specs are read without jax."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest

from btfbench.models import MODELS, SPECS, spec_of
from btfbench.models.registry import check_options, register_spec
from btfbench.models.spec import BUILTIN, ModelSpec, Option, builtin_specs, spec_from_class


@pytest.mark.parametrize("model_id", BUILTIN)
def test_spec_agrees_with_its_class(model_id):
    spec, cls = SPECS[model_id], MODELS[model_id]
    assert cls.spec is spec and spec.load() is cls
    assert (cls.id, cls.per_view, cls.citation, cls.couples_texels) == (spec.id, spec.per_view, spec.citation,
                                                                        spec.couples_texels)
    assert cls.lm_defaults == spec.lm_defaults
    fields = {f.name: f.default for f in dataclasses.fields(cls)}
    assert fields == spec.defaults()                       # every option, with the class's default, in order
    assert list(fields) == [o.name for o in spec.options]
    assert spec.shader_file().is_file() and spec.shader_file().name == f"{model_id}.glsl"
    assert set(spec.precisions) <= {"f32", "f16", "u8"} and {"f32", "f16"} <= set(spec.precisions)
    assert spec.check(spec.defaults()) == spec.defaults()
    cls(**spec.defaults())                                 # the defaults build the model


@pytest.mark.parametrize("model_id", BUILTIN)
def test_range_edges_are_the_class_edges(model_id):
    """An integer option's spec range is the class's own: both ends build the model, one beyond is refused by
    the spec and, where the class checks it, by the class too."""
    spec, cls = SPECS[model_id], MODELS[model_id]
    for opt in spec.options:
        if opt.kind != "int" or opt.range is None:
            continue
        lo, hi = opt.range
        cls(**{opt.name: lo})
        with pytest.raises(ValueError, match=f"{model_id} {opt.name} must be an integer"):
            spec.check({opt.name: lo - 1})
        with pytest.raises(ValueError):
            cls(**{opt.name: lo - 1})
        if hi is not None:
            cls(**{opt.name: hi})
            with pytest.raises(ValueError, match=f"in {lo}..{hi}, got {hi + 1}"):
                spec.check({opt.name: hi + 1})
            with pytest.raises(ValueError):
                cls(**{opt.name: hi + 1})


def test_lafortune_lobe_range_is_its_start_lobes():
    from btfbench.models.lafortune import STANDARD_LOBES

    assert SPECS["lafortune"].option("lobes").range == (1, len(STANDARD_LOBES))


def test_size_knobs_for_the_rate_distortion_study():
    knobs = {mid: {o.name: o.sweep for o in s.knobs} for mid, s in SPECS.items() if mid in BUILTIN}
    assert knobs == {"klobe": {"lobes": (1, 4), "select": ("fixed", "cv")}, "lafortune": {"lobes": (1, 3)},
                     "neural": {"latent": (1, 32), "hidden": (4, 128), "layers": (1, 4)},
                     "pca": {"components": (1, 32)}, "ptm": {"order": (1, 4)}, "raw": {}}


@pytest.mark.parametrize("options, message", [
    ({"lobes": 2.5}, "klobe lobes must be an integer in 1..4, got 2.5"),
    ({"lobes": 5}, "klobe lobes must be an integer in 1..4, got 5"),
    ({"lobes": True}, "klobe lobes must be an integer in 1..4, got True"),
    ({"lobs": 2}, "klobe has no option 'lobs' (its options: lobes (an integer in 1..4), peak_max (a number > 0)"),
    ({"select": "best"}, "klobe select must be fixed or cv, got 'best'"),
    ({"peak_max": 0}, "klobe peak_max must be a number > 0, got 0"),
    ({"exponent_max": 0.1}, "klobe exponent_max must be a number >= 0.25 (or null), got 0.1"),
    ({"folds": "4"}, "klobe folds must be an integer in 2..20, got '4'"),
])
def test_bad_options_give_one_line_naming_model_option_and_range(options, message):
    with pytest.raises(ValueError) as exc:
        check_options("klobe", options)
    assert str(exc.value).startswith(message) and "\n" not in str(exc.value)


def test_good_options_pass_unchanged():
    opts = {"lobes": 3, "select": "cv", "exponent_max": None, "peak_max": 2}
    assert check_options("klobe", opts) == opts
    assert check_options("ptm", {}) == {} and check_options("ptm", {"order": 3}) == {"order": 3}
    with pytest.raises(ValueError, match="raw has no option 'lobes' \\(it has no options\\)"):
        check_options("raw", {"lobes": 2})
    with pytest.raises(ValueError, match="ptm has no option 'lobes' \\(its options: order \\(an integer in 1..4\\)\\)"):
        check_options("ptm", {"lobes": 2})
    with pytest.raises(ValueError, match="unknown model 'nonesuch'"):
        spec_of("nonesuch")


def test_spec_read_from_a_plugin_class_without_one():
    @dataclasses.dataclass(frozen=True)
    class Toy:
        order: int = 2
        scale: float | None = None
        id = "toy"
        per_view = True
        citation = "a toy"

    spec = spec_from_class(Toy)
    assert [(o.name, o.kind, o.default, o.nullable) for o in spec.options] == [("order", "int", 2, False),
                                                                             ("scale", "float", None, True)]
    assert spec.class_path.endswith(":test_spec_read_from_a_plugin_class_without_one.<locals>.Toy")
    with pytest.raises(ValueError, match="toy order must be an integer, got 'x'"):
        spec.check({"order": "x"})


def test_a_second_spec_of_one_id_is_refused():
    other = ModelSpec(id="klobe", citation="", class_path="elsewhere:KLobe", per_view=True, layout="")
    with pytest.raises(ValueError, match="registered twice"):
        register_spec(other)
    with pytest.raises(ValueError, match="kind"):
        Option("x", "complex", 0)


def test_specs_are_read_without_jax():
    code = ("import json, sys\n"
            "import btfbench.models as m\n"
            "specs = m.all_specs()\n"
            "m.check_options('klobe', {'lobes': 3})\n"
            "print(json.dumps({'ids': sorted(specs), 'heavy': sorted(k for k in sys.modules "
            "if k.split('.')[0] in ('jax', 'jaxlib', 'jaxopt', 'optax'))}))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(BUILTIN) <= set(result["ids"]) and result["heavy"] == []
    assert set(builtin_specs()) == set(BUILTIN)
