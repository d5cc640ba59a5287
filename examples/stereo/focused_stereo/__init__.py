"""focused_stereo: stereo matching with confidence inference (DispFullNet + the focused loss)."""

__version__ = "0.1.0"
