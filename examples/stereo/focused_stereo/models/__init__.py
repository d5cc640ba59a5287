"""Stereo networks: DispFullNet with confidence heads, 1-D correlation, left-right consistency."""

from focused_stereo.models.dispfullnet import DispFullNet, MultiScaleOutput, Prediction
from focused_stereo.models.lrc import left_right_consistency

__all__ = ["DispFullNet", "MultiScaleOutput", "Prediction", "left_right_consistency"]
