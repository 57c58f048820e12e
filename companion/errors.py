"""One root exception for the package; every known failure is a subclass.

Entry points catch :class:`TurbineLocError`, print its one-line message and exit 1.
Messages name the file, field or message at fault.
"""

from __future__ import annotations


class TurbineLocError(Exception):
    """Root of every error this package raises on purpose."""


class ConfigError(TurbineLocError):
    """A configuration or description file (TOML, calibration, scenario) is missing or invalid."""


class CalibrationError(ConfigError):
    """A camera calibration file is missing keys, has wrong matrix shapes or impossible values."""


class ValidationError(TurbineLocError):
    """A value passed to a library function is out of range or not finite."""


class ModelError(TurbineLocError):
    """A CNN checkpoint or ONNX file is missing, malformed or of the wrong architecture."""


class DataError(TurbineLocError):
    """A dataset or annotation file (e.g. COCO keypoints) is missing or malformed."""


class LogError(TurbineLocError):
    """An MCAP session log is truncated, corrupt or not one of ours."""


class LinkError(TurbineLocError):
    """The autopilot link (MAVSDK/MAVLink) failed or sent something unusable."""


def require_finite(name: str, value: object) -> None:
    """Raise :class:`ValidationError` naming ``name`` if ``value`` holds NaN or infinity."""
    import numpy as np

    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{name} must be finite, got {arr.tolist()!r}")
