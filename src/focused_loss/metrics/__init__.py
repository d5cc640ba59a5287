"""Evaluation of predicted confidence and of regression accuracy."""

from focused_loss.metrics.confidence import (
    auc,
    auc_ratio,
    ause,
    default_densities,
    default_fractions,
    optimal_auc,
    oracle_roc_curve,
    roc_curve,
    sparsification_curve,
)

__all__ = [
    "auc",
    "auc_ratio",
    "ause",
    "default_densities",
    "default_fractions",
    "optimal_auc",
    "oracle_roc_curve",
    "roc_curve",
    "sparsification_curve",
]
