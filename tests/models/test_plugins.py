"""Model plugins: the example package ``examples/hsh-plugin`` through an explicit spec and as an installed
entry point, and clear errors for bad specs.

``tests/conftest.py`` registers the example by its spec (``btfbench_hsh:HSH``) before collection, so the model
contract (tests/models/test_contract.py) runs over it like over the built-ins.  The entry-point test really
installs the package (``pip install --no-deps --no-build-isolation --target``: no network, no change to this
environment) and runs the CLI in a fresh interpreter that sees it only through its ``entry_points.txt``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import btfbench.models
from btfbench.data.container import BTF
from btfbench.data.directions import ubo2003
from btfbench.data.io import save_native
from btfbench.fitting.driver import fit_btf
from btfbench.models.plugins import load_plugin

from ..conftest import EXAMPLE_PLUGIN

hsh = pytest.importorskip("btfbench_hsh")


def _hsh_btf(rng, order=3, views=(0, 7, 30), texels=3):
    """A BTF rendered from known HSH coefficients: ``(btf, coeffs [V, H, W, K])``."""
    s = ubo2003()
    k = order * order
    coeffs = rng.normal(0.0, 0.05, (len(views), texels, texels, k))
    coeffs[..., 0] += 1.0
    y = np.einsum("lk,vhwk->vlhw", hsh.hsh_basis(s.vectors, order), coeffs)
    y = np.concatenate([y, np.repeat(y[-1:], len(s) - len(views), axis=0)])
    colour = np.array([1.2, 1.0, 0.7]) / (np.array([1.2, 1.0, 0.7]) @ [0.2126, 0.7152, 0.0722])
    data = np.broadcast_to((y[..., None] * colour).astype(np.float32), (len(s),) + y.shape[1:] + (3,)).copy()
    full = BTF(data, s, s, name="hsh-known")  # the first len(views) views carry the fields, the rest repeat
    return full.subset(views=list(range(len(views)))), coeffs


def test_spec_registers_the_example_and_fit_recovers_known_coefficients(rng):
    cls = load_plugin("btfbench_hsh:HSH")
    assert btfbench.models.MODELS["hsh"] is cls
    assert load_plugin("btfbench_hsh:HSH") is cls  # idempotent
    btf, coeffs = _hsh_btf(rng)
    fit = fit_btf(btfbench.models.get_model("hsh", order=3), btf)
    assert fit.per_view and fit.params["coeffs"].shape == coeffs.shape
    np.testing.assert_allclose(fit.params["coeffs"], coeffs, atol=2e-5)  # linear model: exact up to float32
    assert fit.stats["converged"].all() and fit.record["model"] == "hsh"


@pytest.mark.parametrize("spec, problem", [
    ("no_such_module_xyz:Model", "cannot import"),
    ("btfbench_hsh:Nope", "has no 'Nope'"),
    ("math:pi", "not a btfbench.models.base.Model subclass"),
    (":HSH", "expected 'module:Class'"),
])
def test_bad_specs_give_one_clear_error(spec, problem):
    with pytest.raises(ValueError, match=problem) as exc:
        load_plugin(spec)
    assert spec in str(exc.value)


@pytest.fixture(scope="module")
def installed_plugin(tmp_path_factory):
    """``examples/hsh-plugin`` installed into a scratch folder: its ``PYTHONPATH`` entry."""
    target = tmp_path_factory.mktemp("site")
    build = tmp_path_factory.mktemp("build")
    src = build / "hsh-plugin"
    import shutil

    shutil.copytree(EXAMPLE_PLUGIN, src)  # pip builds in place; keep the repository clean
    result = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
                             "--no-index", "--quiet", "--target", str(target), str(src)],
                            capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        pytest.fail(f"pip could not install the example plugin:\n{result.stdout}\n{result.stderr}")
    assert list(target.glob("btfbench_hsh-*.dist-info/entry_points.txt"))
    return target


def _cli(args, pythonpath, cwd):
    env = dict(os.environ, PYTHONPATH=str(pythonpath), BTFBENCH_JAX_CACHE="off")
    return subprocess.run([sys.executable, "-m", "btfbench.cli", *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300)


# 11 s (pip-installs the example): `pytest -m slow` and CI; the --plugin test below runs the CLI by default
@pytest.mark.slow
def test_installed_entry_point_is_found_by_the_cli(installed_plugin, tmp_path, rng):
    btf, coeffs = _hsh_btf(rng, order=2, views=(0, 12), texels=2)
    save_native(btf, tmp_path / "data.btfn")
    out = tmp_path / "hsh.fit"
    fit = _cli(["fit", str(tmp_path / "data.btfn"), "--model", "hsh", "-o", str(out), "--quiet"],
               installed_plugin, tmp_path)
    assert fit.returncode == 0, fit.stderr
    score = _cli(["score", str(tmp_path / "data.btfn"), str(out), "--json"], installed_plugin, tmp_path)
    assert score.returncode == 0, score.stderr
    assert json.loads(score.stdout)["rmse"] < 1e-4
    # Without the plugin on the path the same fit folder names a model nobody registered: one clear error.
    bare = _cli(["score", str(tmp_path / "data.btfn"), str(out)], tmp_path / "nowhere", tmp_path)
    assert bare.returncode == 2 and "hsh" in bare.stderr and "Traceback" not in bare.stderr


def test_example_ships_its_glsl_hook():
    hook = Path(hsh.HSH.glsl_hook)
    assert hook.is_file() and "model_luminance" in hook.read_text() and "model_load" in hook.read_text()


def test_cli_plugin_flag_registers_a_model_that_is_not_installed(tmp_path, rng):
    btf, coeffs = _hsh_btf(rng, order=2, views=(0, 12), texels=2)
    save_native(btf, tmp_path / "data.btfn")
    out = tmp_path / "hsh2.fit"
    spec = ["--plugin", "btfbench_hsh:HSH"]
    fit = _cli(["fit", str(tmp_path / "data.btfn"), "--model", "hsh", "--model-option", "order=2", "-o", str(out),
                "--quiet", *spec], EXAMPLE_PLUGIN, tmp_path)
    assert fit.returncode == 0, fit.stderr
    params = np.load(out / "params.npz")["param__coeffs"]
    assert params.shape == coeffs.shape  # order 2: 4 coefficients
    np.testing.assert_allclose(params, coeffs, atol=2e-5)
    score = _cli(["score", str(tmp_path / "data.btfn"), str(out), "--json", *spec], EXAMPLE_PLUGIN, tmp_path)
    assert score.returncode == 0, score.stderr
    bad = _cli(["fit", str(tmp_path / "data.btfn"), "--model", "hsh", "-o", str(tmp_path / "x.fit"),
                "--plugin", "btfbench_hsh:Missing"], EXAMPLE_PLUGIN, tmp_path)
    assert bad.returncode == 2 and "btfbench_hsh:Missing" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "x.fit").exists()
