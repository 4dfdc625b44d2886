"""Reflectance models, one per file, registered once by id in :data:`MODELS`."""

from .base import FIT_FORMAT, MODELS, Fit, Model, get_model, register

# Explicit registration, one import per model file (no discovery).
from . import klobe, lafortune, pca, ptm, raw  # noqa: E402,F401

__all__ = ["FIT_FORMAT", "MODELS", "Fit", "Model", "get_model", "register"]
