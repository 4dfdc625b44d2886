"""The context factory fails with one clear exception class when EGL is unavailable."""

import pytest

import btfbench.gpu.context as context


def test_missing_egl_raises_gl_unavailable_and_remembers_it(monkeypatch):
    import moderngl

    def no_egl(**kwargs):
        raise Exception("eglGetDisplay failed")  # what glcontext raises

    monkeypatch.setattr(context, "_CONTEXT", None)
    monkeypatch.setattr(context, "_FAILURE", None)
    monkeypatch.setattr(moderngl, "create_standalone_context", no_egl)
    with pytest.raises(context.GLUnavailableError, match=r"no headless OpenGL 4\.5 context through EGL.*"
                                                         r"eglGetDisplay failed.*--device cpu"):
        context.get_context()
    monkeypatch.setattr(moderngl, "create_standalone_context", lambda **kw: pytest.fail("retried"))
    with pytest.raises(context.GLUnavailableError):
        context.get_context()                    # fails fast, no second attempt
    assert context.gl_available() is False


@pytest.mark.gl
def test_one_shared_context(gl):
    assert context.get_context() is gl
    assert gl.version_code >= context.REQUIRED_GL
