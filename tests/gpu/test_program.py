"""The GLSL loader: include resolution, include-once, define insertion, hook selection, cycle guard."""

import pytest

from btfbench.gpu.program import SHADER_DIR, ShaderIncludeError, load_source


def _write(root, files):
    for name, text in files.items():
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def test_includes_resolve_relative_then_root_and_once(tmp_path):
    _write(tmp_path, {
        "main.glsl": '#version 450 core\n#include "a.glsl"\n#include "sub/b.glsl"\nvoid main() {}\n',
        "a.glsl": "float a_fn() { return 1.0; }\n",
        "sub/b.glsl": '#include "../a.glsl"\n#include "c.glsl"\nfloat b_fn() { return 2.0; }\n',
        "sub/c.glsl": "float c_fn() { return 3.0; }\n",
    })
    src = load_source("main.glsl", {"LOBES": 2, "FLAG": True, "OFF": None}, root=tmp_path)
    assert src.splitlines()[0] == "#version 450 core"
    assert src.splitlines()[1:3] == ["#define LOBES 2", "#define FLAG"]
    assert "OFF" not in src
    assert src.count("float a_fn()") == 1          # included twice, expanded once
    assert src.count("float c_fn()") == 1          # relative to sub/
    assert src.index("float a_fn()") < src.index("float b_fn()")
    assert "#include" not in src.replace("// begin", "").replace("// end", "")


def test_include_name_takes_a_define(tmp_path):
    _write(tmp_path, {"m.glsl": '#include "hooks/{MODEL}.glsl"\n', "hooks/klobe.glsl": "// klobe hook\n"})
    assert "// klobe hook" in load_source("m.glsl", {"MODEL": "klobe"}, root=tmp_path)
    with pytest.raises(ShaderIncludeError, match="needs define 'MODEL'"):
        load_source("m.glsl", root=tmp_path)


def test_include_cycle_is_a_clear_error(tmp_path):
    _write(tmp_path, {"a.glsl": '#include "b.glsl"\n', "b.glsl": '#include "c.glsl"\n',
                      "c.glsl": '#include "a.glsl"\n'})
    with pytest.raises(ShaderIncludeError, match=r"#include cycle: a\.glsl -> b\.glsl -> c\.glsl -> a\.glsl"):
        load_source("a.glsl", root=tmp_path)


def test_self_include_and_missing_file(tmp_path):
    _write(tmp_path, {"s.glsl": '#include "s.glsl"\n', "m.glsl": '#include "nope.glsl"\n'})
    with pytest.raises(ShaderIncludeError, match="cycle: s.glsl -> s.glsl"):
        load_source("s.glsl", root=tmp_path)
    with pytest.raises(ShaderIncludeError, match="'nope.glsl' not found"):
        load_source("m.glsl", root=tmp_path)


def test_every_model_hook_exists_and_the_shared_program_expands():
    for model in ("klobe", "ptm", "lafortune", "pca", "raw"):
        assert (SHADER_DIR / "models" / f"{model}.glsl").is_file()
        src = load_source("btf.frag.glsl", {"MODEL": model, "MAX_LIGHTS": 8})
        assert src.count("void interp4(") == 1
        assert src.count("void model_load(") == 1


def test_includes_map_an_include_to_a_file_outside_the_root(tmp_path):
    """How a plugin's hook enters the shared program: the (expanded) include name maps to its file, whose own
    relative includes resolve next to it, then under the root."""
    _write(tmp_path, {"root/m.glsl": '#include "hooks/{MODEL}.glsl"\n', "root/lib.glsl": "float lib_fn();\n",
                      "plugin/h.glsl": '#include "near.glsl"\n#include "lib.glsl"\n// plugin hook\n',
                      "plugin/near.glsl": "float near_fn();\n"})
    src = load_source("m.glsl", {"MODEL": "mine"}, root=tmp_path / "root",
                      includes={"hooks/mine.glsl": tmp_path / "plugin" / "h.glsl"})
    assert "// plugin hook" in src and "float near_fn();" in src and "float lib_fn();" in src
    with pytest.raises(ShaderIncludeError, match="not found"):
        load_source("m.glsl", {"MODEL": "mine"}, root=tmp_path / "root",
                    includes={"hooks/mine.glsl": tmp_path / "plugin" / "missing.glsl"})


def test_model_hook_is_the_builtin_file_or_the_models_own():
    from importlib.resources import files

    from btfbench.gpu.program import model_hook
    from btfbench.models import get_model

    assert model_hook(get_model("klobe")) == SHADER_DIR / "models" / "klobe.glsl"

    class Plugin:
        id = "mine"
        glsl_hook = files("btfbench.gpu") / "shaders" / "models" / "ptm.glsl"      # a Traversable

    hook = model_hook(Plugin())
    src = load_source("btf.frag.glsl", {"MODEL": "mine", "N_LIGHTS": 1}, includes={"models/mine.glsl": hook})
    assert src.count("void model_load(") == 1 and "ptm hook" in src.lower()

