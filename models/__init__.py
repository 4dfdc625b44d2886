"""Reflectance models, one per file, registered once by id in :data:`MODELS`."""

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")

from btfbench.models.base import Model, StreamFit
from btfbench.models.registry import MODELS, check_fit, get_model, load_fit, model_class, model_of, register
from btfbench.models.plugins import load_plugin, load_plugins

# Explicit registration, one import per model file (no discovery).
from btfbench.models import klobe, lafortune, neural, pca, ptm, raw  # noqa: E402,F401

__all__ = ["MODELS", "Model", "StreamFit", "check_fit", "get_model", "load_fit", "load_plugin", "load_plugins", "model_class", "model_of",
           "register"]
