"""Vision front end: from marker pixels to the bearing and the pad normal.

Conventions (see ``docs/vision.md``): B = UAV body, T = pad (origin at its centre, plane z = 0, +z into
the pad), C = OpenCV camera frame. ``R`` maps B-vectors to T, ``xi`` is the pad centre -> body origin in
B, ``R_BC``/``p_BC`` mount the camera on the body. ``bearing = (xi + p_BC)/|xi + p_BC|``,
``normal = R^T e3``, both in B.

OpenCV (``pip install 'relnav[vision]'``) is imported lazily, on first use.
"""

from .camera import Camera
from .detect import BACKENDS, MarkerDetection, detect, detect_markers
from .measure import CameraMotion, MeasureConfig, MeasurementQuality, VisionMeasurement, measure
from .pad import Pad, corner_id, dictionary_bits
from .render import render
from .synth import pad_in_camera, project, true_bearing_normal, vision_from_pose

__all__ = [
    "BACKENDS",
    "Camera",
    "CameraMotion",
    "MarkerDetection",
    "MeasureConfig",
    "MeasurementQuality",
    "Pad",
    "VisionMeasurement",
    "corner_id",
    "detect",
    "detect_markers",
    "dictionary_bits",
    "measure",
    "pad_in_camera",
    "project",
    "render",
    "true_bearing_normal",
    "vision_from_pose",
]
