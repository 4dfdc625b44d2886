"""Reflectance models, one per file, registered once by id in :data:`MODELS`."""

from .base import FIT_FORMAT, MODELS, Fit, Model, get_model, register

__all__ = ["FIT_FORMAT", "MODELS", "Fit", "Model", "get_model", "register"]
