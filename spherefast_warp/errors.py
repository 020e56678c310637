"""The one small exception hierarchy of spherefast.

Every error the library raises on bad input is a :class:`SphereFastError`, so a caller
can catch the whole family at once, or one kind of mistake precisely.
"""

from __future__ import annotations


class SphereFastError(Exception):
    """Base class of every error raised by spherefast on bad input or state."""


class CalibrationError(SphereFastError, ValueError):
    """A calibration file or camera-model parameter is malformed or unusable."""


class ImageShapeError(SphereFastError, ValueError):
    """An image has the wrong size, number of channels or dtype for the detector."""


class ParameterError(SphereFastError, ValueError):
    """A detector or LUT option is out of range or of the wrong type."""


class DeviceError(SphereFastError, RuntimeError):
    """The requested Warp device does not exist or could not be initialised."""


class CalibrationWarning(UserWarning):
    """A calibration is usable but suspicious (e.g. a poor inverse polynomial)."""
