"""The browser viewer (:mod:`btfbench.gpu.webgl`, :mod:`btfbench.gpu.browser`, ``gpu/viewer/``).

Without a browser: the GLSL ES variant is the shared program itself, rewritten mechanically (every line of the
desktop source is in it, in order); desktop-only constructs are refused; the page and its blobs.

In headless Chromium (skipped, with the install command, when there is none): render targets (float32, float16,
the 8-bit fallback) and float16 parameters against the desktop renderer; side by side and the heat map; a drag
orbits the camera and a shift-drag moves the light; the page from disk makes no network request; the served
page fetches its binary blobs and draws the same frame; missing page data is a clear error.  The parity of
every model with ``btfbench render`` is in ``tests/cli/test_view.py``.

Images are compared as 8-bit sRGB in [0, 1]; ``mean |diff| <= 0.01`` is the stated bound (edges may differ
by rasterisation between llvmpipe and SwiftShader).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from btfbench.data.colour import srgb_encode
from btfbench.gpu.browser import PageError, capture_frame, viewer_ready
from btfbench.gpu.packing import pack_fit
from btfbench.gpu.program import load_source
from btfbench.gpu.webgl import ES_VERSION, ShaderPortError, ViewState, build_page, es_shaders, serve, to_es
from btfbench.models import MODELS
from tests.gpu.browser_fixtures import chromium, chromium_exe, save_failure, srgb_of  # noqa: F401

MODEL_IDS = ("klobe", "ptm", "lafortune", "pca", "raw")


def _manifest(folder) -> dict:
    text = (folder / "data" / "manifest.js").read_text()
    return json.loads(text[text.index("window.BTFBENCH_MANIFEST=") + len("window.BTFBENCH_MANIFEST="):].rstrip(";\n"))


def _subsequence(needles, haystack) -> bool:
    it = iter(haystack)
    return all(any(line == h for h in it) for line in needles)


# --- GLSL ES derivation ----------------------------------------------------------------------------------

@pytest.mark.parametrize("model_id", sorted(MODELS))          # the plugin model (hsh) included
def test_es_variant_is_the_shared_program_rewritten(fit_factory, model_id):
    packed = pack_fit(fit_factory(model_id))
    es = es_shaders(packed)
    defines = dict(packed.defines, USE_INDEX=0, TEXEL_FILTER=1)           # the bilinear texel filter
    for stage, name in (("vertex", "btf.vert.glsl"), ("fragment", "btf.frag.glsl")):
        desktop = load_source(name, defines, includes=packed.includes).splitlines()
        assert desktop[0] == "#version 450 core"
        lines = es[stage].splitlines()
        assert lines[0] == ES_VERSION and "#version 450 core" not in es[stage]
        rename = stage == "fragment"
        expected = [ln.replace("void main()", "void btf_main()") if rename else ln for ln in desktop[1:]]
        assert _subsequence(expected, lines), f"{stage}: a line of the shared source is missing or reordered"
        precision = lines.index("precision highp float;")
        build_defines = [f"#define {k} {v}" for k, v in defines.items()]
        assert lines[1:precision] == build_defines, "the precision block must follow the build defines"
        assert "precision highp sampler2DArray;" in lines and "#define N_LIGHTS" not in es[stage]
    hook = packed.hook.read_text().splitlines()
    assert _subsequence([ln for ln in hook if not ln.startswith("#include")], es["fragment"].splitlines())
    assert es["fragment"].count("void main()") == 1 and es["fragment"].count("btf_main();") == 1


def test_desktop_only_glsl_is_refused_naming_the_file(tmp_path, fit_factory):
    packed = pack_fit(fit_factory("ptm"))
    defines = dict(packed.defines, USE_INDEX=0, N_LIGHTS=1)
    for body, what in (("vec4 g = textureGather(u_params, vec3(0.0));", "textureGather"),
                       ("double d = 1.0;", "double"),
                       ("layout(binding = 3) uniform sampler2D u_extra;", "layout")):
        hook = tmp_path / "hook.glsl"
        hook.write_text(packed.hook.read_text() + "\n" + body + "\n")
        source = load_source("btf.frag.glsl", defines, includes={"models/ptm.glsl": hook})
        with pytest.raises(ShaderPortError, match=rf"models/ptm\.glsl.*{what}"):
            to_es(source, "fragment", "btf.frag.glsl")
    # a comment may mention anything
    source = load_source("btf.frag.glsl", defines, includes=packed.includes).replace(
        "void main()", "// double textureGather(\nvoid main()")
    assert to_es(source, "fragment").startswith(ES_VERSION)
    with pytest.raises(ShaderPortError, match="450 core"):
        to_es("#version 330\nvoid main() {}\n", "fragment")


# --- the page --------------------------------------------------------------------------------------------

def test_page_holds_the_packed_fits_and_shares_cube_maps(tmp_path, fit_factory):
    import base64

    klobe, ptm = fit_factory("klobe"), fit_factory("ptm")
    for embed in (True, False):
        folder = tmp_path / f"page-{embed}"
        folder.mkdir()
        index = build_page([klobe, ptm], folder, labels=["a", "b"], embed=embed)
        m = _manifest(folder)
        assert [f["label"] for f in m["fits"]] == ["a", "b"] and m["state"]["panels"] == [0, 1]
        assert m["fits"][0]["textures"]["u_view_a"]["blob"] == m["fits"][1]["textures"]["u_view_a"]["blob"]
        params = m["blobs"][m["fits"][0]["textures"]["u_params"]["blob"]]
        assert params["shape"] == list(pack_fit(klobe).params.shape) and params["dtype"] == "f32"
        for name, spec in m["blobs"].items():
            if embed:
                text = (folder / "data" / f"{name}.js").read_text()
                payload = base64.b64decode(re.search(r'="([A-Za-z0-9+/=]*)";', text).group(1))
                assert f'src="data/{name}.js"' in index.read_text()
            else:
                payload = (folder / spec["file"]).read_bytes()
                assert not (folder / "data" / f"{name}.js").exists()
            assert len(payload) == spec["bytes"]
        for page_file in ("index.html", "viewer.js", "viewer.css"):
            assert not re.search(r"https?://", (folder / page_file).read_text()), f"{page_file} links outside"
    half = tmp_path / "half"
    half.mkdir()
    build_page([klobe], half, dtype="f16")
    m = _manifest(half)
    assert m["blobs"][m["fits"][0]["textures"]["u_params"]["blob"]]["dtype"] == "f16"


def test_view_state_is_checked():
    with pytest.raises(ValueError, match="unknown scene"):
        ViewState(scene="cube").check(1)
    with pytest.raises(ValueError, match="1..4 fits"):
        ViewState(panels=[0, 0, 0, 0, 0]).check(1)
    with pytest.raises(ValueError, match="reference 2 outside"):
        ViewState(diff=2).check(2)
    with pytest.raises(ValueError, match="render target"):
        ViewState(target="rgb10").check(1)


# --- in the browser --------------------------------------------------------------------------------------

def _desktop_srgb(fit, state: ViewState, dtype="f32") -> np.ndarray:
    """``btfbench render``'s PNG pixels of the same frame, from the desktop GL renderer."""
    from btfbench.gpu.render import render
    from btfbench.gpu.scene import Camera, Light

    lights = [Light.directional(t, p) for t, p in state.lights]
    rgb, _ = render(fit, state.scene, Camera(*state.view), lights, size=state.size, dtype=dtype)
    return np.round(np.asarray(srgb_encode(np.clip(rgb * state.exposure, 0, 1))) * 255.0) / 255.0


@pytest.fixture(scope="module")
def pages(tmp_path_factory, fit_factory):
    """Embedded viewer pages by name: ``pca`` (f32), ``pca16`` (f16 parameters), ``pca8`` (8-bit parameters),
    ``pair`` (klobe, ptm), ``same`` (klobe twice)."""
    root = tmp_path_factory.mktemp("pages")
    fits = {m: fit_factory(m, smooth=True) for m in ("klobe", "ptm", "pca")}
    out = {}
    for name, members, dtype in (("pca", ["pca"], "f32"), ("pca16", ["pca"], "f16"), ("pca8", ["pca"], "u8"),
                                 ("pair", ["klobe", "ptm"], "f32"), ("same", ["klobe", "klobe"], "f32")):
        folder = root / name
        folder.mkdir()
        out[name] = build_page([fits[m] for m in members], folder, labels=members, dtype=dtype)
    out["fits"] = fits
    return out


@pytest.mark.gl
@pytest.mark.parametrize("target, dtype", [("float32", "f32"), ("float16", "f32"), ("rgba8", "f32"), ("auto", "f16"),
                                           ("auto", "u8")])
def test_render_targets_and_half_float_parameters_match_the_desktop(chromium, pages, gl, tmp_path, target, dtype):
    state = ViewState(scene="torus", view=(55.0, 35.0), lights=[(40.0, 200.0), (20.0, 10.0)], size=64,
                      exposure=0.8, target=target)
    page = pages[{"f32": "pca", "f16": "pca16", "u8": "pca8"}[dtype]]
    png, info = capture_frame(page, state.to_json(), browser=chromium)
    assert info["target"] == ("float32" if target == "auto" else target)
    shot, ref = srgb_of(png), _desktop_srgb(pages["fits"]["pca"], state, dtype)
    assert (ref.max(-1) > 0).mean() > 0.3, "the reference frame is mostly empty"
    err = np.abs(shot - ref).mean()
    assert err <= 0.01, f"mean |diff| {err:.4f} ({save_failure(tmp_path, target, shot, ref)})"


def test_side_by_side_and_heat_map(chromium, pages):
    state = ViewState(scene="sphere", view=(50.0, 20.0), lights=[(35.0, 80.0)], size=48)
    pair = srgb_of(capture_frame(pages["pair"], dict(state.to_json(), panels=[0, 1]), browser=chromium)[0])
    single = [srgb_of(capture_frame(pages["pair"], dict(state.to_json(), panels=[i]), browser=chromium)[0])
              for i in (0, 1)]
    assert pair.shape == (48, 96, 3)
    np.testing.assert_array_equal(pair[:, :48], single[0])
    np.testing.assert_array_equal(pair[:, 48:], single[1])
    assert np.abs(single[0] - single[1]).mean() > 0.01, "the two models should look different"

    # heat map against fit 0: its own panel stays the image, the other shows |sRGB difference|
    heat = srgb_of(capture_frame(pages["pair"], dict(state.to_json(), panels=[0, 1], diff=0, heat_range=0.02),
                                 browser=chromium)[0])
    np.testing.assert_array_equal(heat[:, :48], single[0])
    differs = np.abs(single[1] - single[0]).mean(-1)
    hot = heat[:, 48:].max(-1)
    assert np.mean(hot[differs == 0] < 0.1) > 0.97            # equal 8-bit pixels: (nearly) black
    assert np.mean(hot[differs > 0.02] > 0.9) > 0.97         # at or above full scale: the bright end
    assert np.corrcoef(differs.ravel(), hot.ravel())[0, 1] > 0.7
    # the same fit twice: the heat map is black everywhere
    same = srgb_of(capture_frame(pages["same"], dict(state.to_json(), panels=[0, 1], diff=0), browser=chromium)[0])
    assert same[:, 48:].max() == 0.0 and same[:, :48].max() > 0.2


def _canvas_centre(page) -> tuple[float, float]:
    r = page.evaluate("(() => { const r = document.getElementById('btf-canvas').getBoundingClientRect();"
                      " return [r.left + r.width / 2, r.top + r.height / 2]; })()")
    return float(r[0]), float(r[1])


def test_a_drag_orbits_the_camera_and_a_shift_drag_moves_the_light(chromium, pages):
    page = chromium.open(pages["pair"].as_uri())
    try:
        viewer_ready(page)
        page.evaluate("window.btfViewer.setState({scene: 'sphere', view: [40, 0], lights: [[30, 60]], size: 96})")
        page.evaluate("window.btfViewer.nextFrame()")
        before, state0 = page.evaluate("window.btfViewer.snapshot()"), page.evaluate("window.btfViewer.getState()")
        x, y = _canvas_centre(page)
        page.mouse_drag((x, y), (x + 60, y - 20))
        page.evaluate("window.btfViewer.nextFrame()")
        after, state1 = page.evaluate("window.btfViewer.snapshot()"), page.evaluate("window.btfViewer.getState()")
        assert state1["view"] != state0["view"] and state1["lights"] == state0["lights"]
        assert after != before
        assert srgb_of(_bytes(after)).shape == (96, 192, 3)
        assert "view=" + ",".join(f"{v:g}" for v in np.round(state1["view"], 2)) in page.evaluate("location.hash")

        page.mouse_drag((x, y), (x - 40, y + 30), shift=True)
        page.evaluate("window.btfViewer.nextFrame()")
        lit, state2 = page.evaluate("window.btfViewer.snapshot()"), page.evaluate("window.btfViewer.getState()")
        assert state2["view"] == state1["view"] and state2["lights"] != state1["lights"]
        assert lit != after

        page.evaluate("window.btfViewer.setState({animate: true})")
        text = page.wait_for("(() => { const t = document.getElementById('fps').textContent;"
                             " return /[0-9.]+ fps/.test(t) && !/^0.0 fps/.test(t) ? t : null; })()", timeout=20)
        assert re.match(r"[0-9.]+ fps · [0-9.]+ ms/frame", text)
        assert page.exceptions() == []
    finally:
        page.close()


def _bytes(data_url: str) -> bytes:
    import base64

    return base64.b64decode(data_url.split(",", 1)[1])


def test_page_from_disk_needs_no_network(chromium, pages):
    page = chromium.open(pages["pair"].as_uri() + "#headless=1")
    try:
        viewer_ready(page)
        page.evaluate("window.btfViewer.frame({scene: 'torus', size: 32})")
        urls = page.requests
        assert urls and all(u.startswith("file://") for u in urls), [u for u in urls if not u.startswith("file://")]
        assert any(u.endswith("/viewer.js") for u in urls) and any("/data/cube-views" in u for u in urls)
    finally:
        page.close()


def test_served_page_fetches_binary_blobs_and_draws_the_same_frame(chromium, pages, tmp_path, fit_factory):
    folder = tmp_path / "served"
    folder.mkdir()
    build_page([pages["fits"]["klobe"], pages["fits"]["ptm"]], folder, labels=["klobe", "ptm"], embed=False)
    server = serve(folder, "127.0.0.1", 0)
    try:
        host, port = server.server_address[:2]
        assert host == "127.0.0.1"
        state = dict(ViewState(scene="sphere", view=(30.0, 45.0), lights=[(50.0, 10.0)], size=40,
                               panels=[0, 1]).to_json())
        page = chromium.open(f"http://127.0.0.1:{port}/index.html#headless=1")
        try:
            viewer_ready(page)
            served = srgb_of(_bytes(page.evaluate(f"window.btfViewer.frame({json.dumps(state)})")))
            assert any(u.endswith(".bin") for u in page.requests)
        finally:
            page.close()
    finally:
        server.shutdown()
        server.server_close()
    from_disk = srgb_of(capture_frame(pages["pair"], state, browser=chromium)[0])
    np.testing.assert_array_equal(served, from_disk)


def test_missing_page_data_is_a_clear_error(chromium, tmp_path, fit_factory):
    folder = tmp_path / "broken"
    folder.mkdir()
    build_page([fit_factory("ptm")], folder)
    victim = sorted((folder / "data").glob("fit0-params-*.js"))[0]
    victim.unlink()
    with pytest.raises(PageError, match=rf"{re.escape(victim.name)} did not load") as info:
        capture_frame(folder / "index.html", {}, browser=chromium)
    assert info.value.kind == "data"
    served_only = tmp_path / "served-only"
    served_only.mkdir()
    build_page([fit_factory("ptm")], served_only, embed=False)
    with pytest.raises(PageError, match="cannot fetch data/.*embedded data of btfbench view --out"):
        capture_frame(served_only / "index.html", {}, browser=chromium)
