"""Trajectory prediction methods behind one interface (``base.Predictor``) and one registry."""
from pvi.models.base import Batch, Predictor, iter_batches, sample_targets
from pvi.models.registry import MODELS, build_model

__all__ = ["Batch", "MODELS", "Predictor", "build_model", "iter_batches", "sample_targets"]
