"""The error every calibration raises when its data cannot give a trustworthy result."""

from __future__ import annotations

__all__ = ["CalibrationError"]


class CalibrationError(ValueError):
    """A calibration cannot be computed or its result is not plausible: the message says
    what (which quantity), where (which part of the run) and why."""
