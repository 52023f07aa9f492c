"""Detectors: the protocol and registry (base), the pillar detector, training and inference.

Public entry points: :func:`ss3dctl.detector.fit.pretrain`, :func:`ss3dctl.detector.fit.train`,
:func:`ss3dctl.steps.predict.predict`; :func:`get_detector` / :func:`register_detector` for the
registry. Importing this package does not import the training or inference modules.
"""

from ss3dctl.detector.base import (
    BaseDetector,
    Detections,
    Detector,
    Sample,
    available_detectors,
    build_detector,
    get_detector,
    load_detector,
    read_checkpoint,
    register_detector,
)

__all__ = [
    "BaseDetector",
    "Detections",
    "Detector",
    "Sample",
    "available_detectors",
    "build_detector",
    "get_detector",
    "load_detector",
    "read_checkpoint",
    "register_detector",
]
