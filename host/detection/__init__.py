"""Control-point detection (pure): the paper's method and the station's default.

Public API: :func:`detect`, :func:`detect_windows`, :class:`DetectionConfig`,
:class:`ImageGeometry`, :class:`DetectionResult`, :class:`Spot`, :class:`Rejection`,
:func:`predict_targets` (predicted pixels from a rough model, for matching).
"""
from host.detection.config import DetectionConfig, ImageGeometry
from host.detection.detect import METHODS, detect, detect_windows
from host.detection.predict import predict_targets
from host.detection.types import FRAME_FLAGS, REJECTION_REASONS, DetectionResult, Rejection, Spot

__all__ = ["detect", "detect_windows", "DetectionConfig", "ImageGeometry", "DetectionResult",
           "Spot", "Rejection", "METHODS", "REJECTION_REASONS", "FRAME_FLAGS", "predict_targets"]
