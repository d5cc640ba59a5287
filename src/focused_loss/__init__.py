"""focused-loss: uncertainty-aware regression losses that learn a confidence map without labels."""

from . import functional, priors, variance
from .losses import FocusedL1, FocusedL2, MaskedL1
from .multiscale import MultiScaleLoss
from .optimum import optimal_confidence
from .priors import BetaPrior, PowerPrior, Prior, UniformPrior
from .variance import ExponentialVariance, LinearVariance, VarianceMap

__version__ = "0.1.0"

__all__ = [
    "BetaPrior",
    "ExponentialVariance",
    "FocusedL1",
    "FocusedL2",
    "LinearVariance",
    "MaskedL1",
    "MultiScaleLoss",
    "PowerPrior",
    "Prior",
    "UniformPrior",
    "VarianceMap",
    "functional",
    "optimal_confidence",
    "priors",
    "variance",
]
