"""focused-loss: uncertainty-aware regression losses that learn a confidence map without labels."""

__version__ = "0.1.0"
