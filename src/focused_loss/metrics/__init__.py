"""Evaluation of predicted confidence and of regression accuracy.

Per-image curves (:func:`roc_curve`, :func:`sparsification_curve`) are exact and tie-aware;
:class:`ConfidenceEvaluator` and :class:`RegressionEvaluator` accumulate a dataset in fixed memory
and merge across processes. Only ``torch`` is required; ``focused_loss.metrics.tm`` offers
them as ``torchmetrics`` metrics and is not imported here, as it needs ``torchmetrics``.
"""

from focused_loss.metrics.confidence import (
    auc,
    auc_ratio,
    ause,
    default_densities,
    default_fractions,
    optimal_auc,
    oracle_auc,
    oracle_roc_curve,
    roc_curve,
    sparsification_curve,
)
from focused_loss.metrics.evaluators import ConfidenceEvaluator, RegressionEvaluator
from focused_loss.metrics.regression import regression_metrics

__all__ = [
    "ConfidenceEvaluator",
    "RegressionEvaluator",
    "auc",
    "auc_ratio",
    "ause",
    "default_densities",
    "default_fractions",
    "optimal_auc",
    "oracle_auc",
    "oracle_roc_curve",
    "regression_metrics",
    "roc_curve",
    "sparsification_curve",
]
