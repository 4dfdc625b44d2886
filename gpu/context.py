"""The one OpenGL context factory of btfbench.

Every GL object in :mod:`gpu` is created from the context returned by :func:`get_context`; nothing else calls
``moderngl.create_standalone_context``.  The context is headless (EGL), OpenGL 4.5 core: Mesa llvmpipe on a
machine without a GPU, the vendor driver where one exists.  It is created once per process and shared,
because creating EGL contexts repeatedly leaks driver resources and is slow.
"""

from __future__ import annotations

# moderngl is imported inside get_context(): importing btfbench.gpu needs no OpenGL.

__all__ = ["GLUnavailableError", "get_context", "gl_available", "REQUIRED_GL"]

REQUIRED_GL = 450

_CONTEXT = None
_FAILURE: str | None = None


class GLUnavailableError(RuntimeError):
    """No headless OpenGL 4.5 context could be created (no EGL, no driver, or too old a GL)."""


def get_context():
    """The shared headless ``moderngl.Context`` (OpenGL >= 4.5 core through EGL).

    Raises :class:`GLUnavailableError` with the driver's reason when none can be created; the failure is
    remembered so later calls fail fast with the same message.
    """
    global _CONTEXT, _FAILURE
    if _CONTEXT is not None:
        return _CONTEXT
    if _FAILURE is not None:
        raise GLUnavailableError(_FAILURE)
    try:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl", require=REQUIRED_GL)
    except Exception as exc:  # moderngl/glcontext raise plain Exception subclasses for every EGL failure
        _FAILURE = (f"no headless OpenGL {REQUIRED_GL // 100}.{REQUIRED_GL % 100 // 10} context through EGL "
                    f"({type(exc).__name__}: {exc}); use --device cpu")
        raise GLUnavailableError(_FAILURE) from exc
    _CONTEXT = ctx
    return ctx


def gl_available() -> bool:
    """True when :func:`get_context` succeeds (creates the context as a side effect)."""
    try:
        get_context()
    except GLUnavailableError:
        return False
    return True
