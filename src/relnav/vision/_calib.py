"""Calibration file readers behind :meth:`relnav.vision.Camera.from_file` (private).

Formats (recognised from the content, not the extension):

* **ROS** ``sensor_msgs/CameraInfo`` YAML as written by ``camera_calibration`` / ``camera_info_manager``:
  ``image_width``, ``image_height``, ``camera_matrix: {rows, cols, data}``, ``distortion_model``
  (``plumb_bob``, ``rational_polynomial``, ``equidistant``/``fisheye``), ``distortion_coefficients: {data}``;
  also the message as echoed (``width``, ``height``, ``K``/``k``, ``D``/``d``, ``distortion_model``).
* **OpenCV** ``FileStorage`` YAML (``%YAML:1.0`` / ``%YAML 1.2`` header or ``!!opencv-matrix`` tags) or XML: ``camera_matrix`` (or ``cameraMatrix``, ``K``),
  ``distortion_coefficients`` (or ``dist_coeffs``, ``distCoeffs``, ``D``), ``image_width``/``image_height``
  (or ``image_size``/``imageSize``/``cameraResolution``, as OpenCV's interactive calibration writes), optional
  ``distortion_model`` (``fisheye``) or ``fisheye_model: 1``.
* **camodocal / VINS-Mono / VINS-Fusion** ``%YAML:1.0`` camera files: ``model_type: PINHOLE`` (``distortion_parameters:
  {k1, k2, p1, p2}``, ``projection_parameters: {fx, fy, cx, cy}``) or ``KANNALA_BRANDT`` (``projection_parameters:
  {k2, k3, k4, k5, mu, mv, u0, v0}``: ``theta_d = theta + k2 theta^3 + ... + k5 theta^9``, i.e. OpenCV's fisheye
  ``k1..k4``), ``image_width``, ``image_height``; the mounting from ``body_T_cam0`` (VINS-Fusion, camera -> IMU)
  or ``extrinsicRotation``/``extrinsicTranslation`` (VINS-Mono, camera -> IMU) when the same file holds it.
* **Kalibr** camchain YAML: ``cam0: {camera_model: pinhole, intrinsics: [fu, fv, pu, pv],
  distortion_model: radtan | equidistant | none, distortion_coeffs, resolution: [w, h], T_cam_imu}``.
  ``T_cam_imu`` maps IMU-frame points to the camera frame (``p_C = R_cam_imu p_I + t_cam_imu``), so the
  mounting on the body (= the IMU frame) is ``R_BC = R_cam_imu^T``, ``p_BC = -R_cam_imu^T t_cam_imu``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ._util import cv2

try:
    from relnav.errors import ConfigError
except ImportError:  # pragma: no cover - only without relnav.errors
    from ._util import InputError as ConfigError  # type: ignore[assignment]

__all__ = ["read_calibration"]

_ROS_MODELS = {
    "plumb_bob": "pinhole",
    "rational_polynomial": "pinhole",
    "radtan": "pinhole",
    "equidistant": "fisheye",
    "fisheye": "fisheye",
    "kannala_brandt": "fisheye",
    "none": "pinhole",
    "": "pinhole",
}
#: models that declare no distortion (Kalibr's ``none``; ROS writes an empty name for an undistorted camera)
_NO_DISTORTION = ("none", "")


def _err(path: Path, msg: str, where: str | None = None) -> ConfigError:
    return ConfigError(f"{path.name}: {msg}", where=where)


def _num(path: Path, value: Any, n: int | None, where: str) -> np.ndarray:
    if isinstance(value, (bool, np.bool_)) or (
        isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in value)
    ):
        raise _err(path, "must be numbers, not true/false", where)
    try:
        a = np.array(value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise _err(path, "must be numbers", where) from exc
    if n is not None and a.size != n:
        raise _err(path, f"must be {n} numbers, got {a.size}", where)
    if not np.all(np.isfinite(a)):
        raise _err(path, f"must be finite numbers, got {', '.join(str(x) for x in a[~np.isfinite(a)][:3])}", where)
    return a


def _size(path: Path, w: Any, h: Any, where: str) -> tuple[int, int]:
    if isinstance(w, (bool, np.bool_)) or isinstance(h, (bool, np.bool_)):
        raise _err(path, "image size must be two integers, not true/false", where)
    try:
        wi, hi = int(w), int(h)
    except (TypeError, ValueError) as exc:
        raise _err(path, "image size must be two integers", where) from exc
    if wi <= 0 or hi <= 0 or wi != float(w) or hi != float(h):
        raise _err(path, "image size must be two positive integers", where)
    return wi, hi


def _model(path: Path, name: Any, where: str) -> str:
    key = str(name).strip().lower()
    if key not in _ROS_MODELS:
        raise _err(path, f"unsupported distortion model {name!r} (use one of {sorted(_ROS_MODELS)})", where)
    return _ROS_MODELS[key]


def _dist(path: Path, values: Any, model: str, where: str, declared: Any = None) -> np.ndarray | None:
    d = _num(path, values if values is not None else [], None, where)
    if declared is not None and str(declared).strip().lower() in _NO_DISTORTION:
        if np.any(d):
            raise _err(
                path, f"distortion model {declared!r} declares no distortion, but the coefficients are not zero", where
            )
        return None
    if model == "fisheye":
        if d.size not in (0, 4):
            raise _err(path, f"an equidistant (fisheye) model has 4 coefficients, got {d.size}", where)
    elif d.size not in (0, 4, 5, 8, 12, 14):
        raise _err(path, f"{d.size} distortion coefficients (OpenCV takes 4, 5, 8, 12 or 14)", where)
    return d if d.size else None


def _ros(path: Path, y: dict) -> dict[str, Any]:
    if "camera_matrix" in y:
        cm = y["camera_matrix"]
        K = _num(path, cm.get("data") if isinstance(cm, dict) else cm, 9, "camera_matrix").reshape(3, 3)
        dc = y.get("distortion_coefficients", {})
        dvals = dc.get("data") if isinstance(dc, dict) else dc
        size = _size(path, y.get("image_width"), y.get("image_height"), "image_width/image_height")
    else:
        kk = y.get("K", y.get("k"))
        K = _num(path, kk, 9, "K").reshape(3, 3)
        dvals = y.get("D", y.get("d"))
        size = _size(path, y.get("width"), y.get("height"), "width/height")
    name = y.get("distortion_model", "plumb_bob")
    model = _model(path, name, "distortion_model")
    return {
        "K": K,
        "distortion": _dist(path, dvals, model, "distortion_coefficients", name),
        "size": size,
        "model": model,
    }


def _kalibr(path: Path, y: dict, camera: str | int | None) -> dict[str, Any]:
    names = sorted(k for k in y if isinstance(k, str) and k.startswith("cam") and isinstance(y[k], dict))
    if camera is None:
        key = names[0]
    else:
        key = camera if isinstance(camera, str) else f"cam{int(camera)}"
        if key not in y:
            raise _err(path, f"no camera {key!r} in the camchain (has {names})", "camera")
    c = y[key]
    cm = str(c.get("camera_model", "pinhole")).lower()
    if cm != "pinhole":
        raise _err(path, f"{key}: camera_model {cm!r} is not supported (pinhole only)", f"{key}.camera_model")
    fu, fv, pu, pv = _num(path, c.get("intrinsics"), 4, f"{key}.intrinsics")
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    name = c.get("distortion_model") or "radtan"  # absent or null: Kalibr's default
    model = _model(path, name, f"{key}.distortion_model")
    res = c.get("resolution")
    if not isinstance(res, (list, tuple)) or len(res) != 2:
        raise _err(path, "resolution must be [width, height]", f"{key}.resolution")
    out: dict[str, Any] = {
        "K": K,
        "distortion": _dist(path, c.get("distortion_coeffs"), model, f"{key}.distortion_coeffs", name),
        "size": _size(path, res[0], res[1], f"{key}.resolution"),
        "model": model,
    }
    if "T_cam_imu" in c:
        T = _num(path, c["T_cam_imu"], 16, f"{key}.T_cam_imu").reshape(4, 4)
        R_ci, t_ci = _rigid(path, T[:3, :3], T[:3, 3], T[3], f"{key}.T_cam_imu")
        out["R_BC"] = R_ci.T
        out["p_BC"] = -R_ci.T @ t_ci
    return out


#: how far from orthonormal a printed rotation may be (max |R^T R - I|): hand-written files round to 4 decimals
#: (8.8e-5 for EuRoC's); the rotation is re-orthonormalised anyway
ROTATION_TOLERANCE = 1e-3


def _rigid(
    path: Path, R: np.ndarray, t: np.ndarray, last_row: np.ndarray | None, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of a printed rigid transform, ``R`` re-orthonormalised (the file's digits are rounded)."""
    if last_row is not None and not np.allclose(last_row, [0, 0, 0, 1]):
        raise _err(path, "must be a rigid transform [[R, t], [0, 0, 0, 1]]", where)
    if not np.allclose(R.T @ R, np.eye(3), atol=ROTATION_TOLERANCE) or np.linalg.det(R) < 0:
        raise _err(
            path,
            f"rotation part is not a rotation matrix (|R^T R - I| up to "
            f"{float(np.max(np.abs(R.T @ R - np.eye(3)))):.2g}, det {float(np.linalg.det(R)):.3g})",
            where,
        )
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt, t


def _filestorage(path: Path, camera: str | int | None = None, depth: int = 0) -> dict[str, Any]:
    cv = cv2()
    # OpenCV raises cv2.error, or a SystemError from its bindings, on a malformed file or matrix node (e.g. fewer
    # data values than rows x cols, or a non-numeric one)
    try:
        fs = cv.FileStorage(str(path), cv.FILE_STORAGE_READ)
    except (cv.error, SystemError) as exc:
        raise _err(path, f"OpenCV cannot parse it: {_cv_message(exc)}") from None
    try:
        return _filestorage_nodes(path, fs, camera, depth)
    except (cv.error, SystemError) as exc:
        raise _err(path, f"OpenCV cannot read a value: {_cv_message(exc)}") from None
    finally:
        fs.release()


def _cv_message(exc: BaseException) -> str:
    """The reason in an OpenCV error, without its source location (``... error: (-2:Unspecified error) why``)."""
    if isinstance(exc, SystemError):  # the bindings' own failure says nothing about the file
        return "malformed (e.g. a matrix with fewer data values than rows x cols)"
    text = " ".join(str(exc).split())
    m = re.search(r"error: \(-?\d+:[^)]*\) (.*)", text)
    return (m.group(1) if m else text) or "malformed file"


def _real(path: Path, v: Any, what: str, where: str) -> float:
    """A FileStorage number node's value (OpenCV reads a string or an empty node as 1.8e308: checked here)."""
    if v.empty() or not (v.isReal() or v.isInt()):
        raise _err(path, f"{what} must be a number", where)
    return float(v.real())


def _seq_numbers(path: Path, nd: Any, where: str) -> list[float]:
    """The numbers of a FileStorage sequence node."""
    return [_real(path, nd.at(i), f"entry {i}", where) for i in range(nd.size())]


def _filestorage_nodes(path: Path, fs: Any, camera: str | int | None = None, depth: int = 0) -> dict[str, Any]:
    """The calibration fields of an open ``cv2.FileStorage``."""
    if not fs.isOpened():
        raise _err(path, "OpenCV cannot open it")

    def node(*names: str) -> Any:
        for n in names:
            nd = fs.getNode(n)
            if not nd.empty():
                return nd
        return None

    mt = node("model_type")
    if mt is not None and mt.isString():
        return _camodocal(path, node, mt.string())
    try:
        index = 0 if camera is None else int(str(camera).removeprefix("cam"))
    except ValueError:  # a name: only a VINS-Fusion file with several cameras has a choice to make
        if node("cam1_calib") is not None:
            raise _err(path, f"camera must be an index or 'cam<i>', got {camera!r}", "camera") from None
        index = 0
    if node("cam0_calib") is not None and node(f"cam{index}_calib") is None:
        raise _err(path, f"no cam{index}_calib in this VINS-Fusion configuration", "camera")
    ref = node(f"cam{index}_calib")
    if ref is not None and ref.isString() and depth == 0:
        # a VINS-Fusion configuration: the intrinsics in the camera file it names, the mounting here
        target = path.parent / ref.string()
        if not target.is_file():
            raise _err(
                path, f"cam{index}_calib names {ref.string()!r}, which is not a file next to it", f"cam{index}_calib"
            )
        out = _filestorage(target, None, depth + 1)
        out.update(_vins_mounting(path, node, index))
        return out
    k = node("camera_matrix", "cameraMatrix", "K", "intrinsic_matrix")
    if k is None or not k.isMap() and k.mat() is None:
        raise _err(path, "no camera_matrix", "camera_matrix")
    K = _num(path, k.mat(), 9, "camera_matrix").reshape(3, 3)
    d = node("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "distortion")
    dvals = None if d is None else d.mat()
    model, declared = "pinhole", None
    dm = node("distortion_model")
    if dm is not None and dm.isString():
        declared = dm.string()
        model = _model(path, declared, "distortion_model")
    fm = node("fisheye_model")
    if fm is not None and fm.isInt() and int(fm.real()):
        model = "fisheye"
    w, h = node("image_width", "width"), node("image_height", "height")
    if w is not None and h is not None:
        size = _size(path, w.real(), h.real(), "image_width/image_height")
    else:
        sz = node("image_size", "imageSize", "cameraResolution")
        if sz is None:
            raise _err(path, "no image size (image_width/image_height or image_size)", "image_width")
        s = _num(path, _seq_numbers(path, sz, "image_size") if sz.isSeq() else sz.mat(), 2, "image_size")
        size = _size(path, s[0], s[1], "image_size")
    return {
        "K": K,
        "distortion": _dist(path, dvals, model, "distortion_coefficients", declared),
        "size": size,
        "model": model,
    }


#: camodocal's parameter names per model: (intrinsic names fx fy cx cy, distortion names in OpenCV's order)
_CAMODOCAL = {
    "PINHOLE": ("pinhole", ("fx", "fy", "cx", "cy"), ("k1", "k2", "p1", "p2")),
    "KANNALA_BRANDT": ("fisheye", ("mu", "mv", "u0", "v0"), ("k2", "k3", "k4", "k5")),
}


def _camodocal(path: Path, node: Any, model_type: str) -> dict[str, Any]:
    """A camodocal (VINS-Mono / VINS-Fusion) camera file, already open as ``FileStorage`` nodes."""
    key = model_type.strip().upper()
    if key not in _CAMODOCAL:
        raise _err(path, f"model_type {model_type!r} is not supported (use one of {sorted(_CAMODOCAL)})", "model_type")
    model, fnames, dnames = _CAMODOCAL[key]
    proj = node("projection_parameters")
    # PINHOLE keeps its distortion in its own map; KANNALA_BRANDT in projection_parameters
    dmap = node("distortion_parameters") if key == "PINHOLE" else proj

    def values(m: Any, names: tuple[str, ...], where: str) -> np.ndarray:
        if m is None or not m.isMap():
            raise _err(path, f"no {where} map", where)
        return _num(path, [_real(path, m.getNode(n), f"{where}.{n}", f"{where}.{n}") for n in names], len(names), where)

    fx, fy, cx, cy = values(proj, fnames, "projection_parameters")
    d = values(dmap, dnames, "distortion_parameters" if key == "PINHOLE" else "projection_parameters")
    w, h = node("image_width"), node("image_height")
    if w is None or h is None:
        raise _err(path, "no image_width/image_height", "image_width")
    out: dict[str, Any] = {
        "K": np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
        "distortion": _dist(path, d, model, "distortion_parameters"),
        "size": _size(path, w.real(), h.real(), "image_width/image_height"),
        "model": model,
    }
    out.update(_vins_mounting(path, node, 0))  # a camera file describes one camera
    return out


def _vins_mounting(path: Path, node: Any, index: int) -> dict[str, Any]:
    """``R_BC``, ``p_BC`` from VINS-Fusion's ``body_T_cam<i>`` or VINS-Mono's ``extrinsicRotation`` /
    ``extrinsicTranslation``: both are the camera -> IMU transform (``p_I = R p_C + t``), i.e. ``R_BC``, ``p_BC``.
    None with ``estimate_extrinsic: 2`` (VINS then calibrates them online from no prior, so the file's values are
    not a calibration); a rotation without its translation (or the reverse) is an error."""
    est = node("estimate_extrinsic")
    if est is not None and (
        (est.isInt() or est.isReal()) and est.real() == 2 or est.isString() and est.string().strip() == "2"
    ):
        return {}

    def values(nd: Any, n: int, where: str) -> np.ndarray:
        if nd.isSeq():  # a plain list instead of an !!opencv-matrix
            return _num(path, _seq_numbers(path, nd, where), n, where)
        m = nd.mat()
        if m is None:
            raise _err(path, "must be a matrix (!!opencv-matrix) or a list of numbers", where)
        return _num(path, m, n, where)

    name = f"body_T_cam{index}"
    T = node(name)
    if T is not None:
        M = values(T, 16, name).reshape(4, 4)
        R, t = _rigid(path, M[:3, :3], M[:3, 3], M[3], name)
        return {"R_BC": R, "p_BC": t}
    Rn, tn = node("extrinsicRotation"), node("extrinsicTranslation")
    if (Rn is None) != (tn is None):
        raise _err(
            path,
            "extrinsicRotation and extrinsicTranslation go together: one of them is missing",
            "extrinsicRotation" if Rn is None else "extrinsicTranslation",
        )
    if Rn is not None:
        R, t = _rigid(
            path,
            values(Rn, 9, "extrinsicRotation").reshape(3, 3),
            values(tn, 3, "extrinsicTranslation"),
            None,
            "extrinsicRotation",
        )
        return {"R_BC": R, "p_BC": t}
    return {}


def read_calibration(path: str | os.PathLike, *, camera: str | int | None = None) -> dict[str, Any]:
    """Fields of :class:`relnav.vision.Camera` (``K``, ``distortion``, ``size``, ``model`` and, from a
    camchain's ``T_cam_imu``, ``R_BC``/``p_BC``) read from a calibration file (see the module docstring)."""
    try:
        p = Path(os.fspath(path))
    except TypeError as exc:
        raise ConfigError(f"path must be a file name, got {type(path).__name__}", where="path") from exc
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError as exc:
        raise ConfigError(f"{p}: no such calibration file", where="path") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read it ({type(exc).__name__})", where="path") from exc
    head = text.lstrip()[:64]
    if (
        head.startswith("%YAML")
        or head.startswith("<?xml")
        or head.startswith("<opencv_storage")
        or "!!opencv-matrix" in text
    ):
        return _filestorage(p, camera)
    try:
        import yaml  # PyYAML, part of the [vision] extra
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("reading YAML calibration files needs PyYAML: pip install 'relnav[vision]'") from exc
    try:
        y = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise _err(p, f"not valid YAML{at}") from exc
    if not isinstance(y, dict):
        raise _err(p, "not a calibration file (expected a YAML mapping)")
    try:
        if "camera_matrix" in y or "K" in y or "k" in y:
            return _ros(p, y)
        if any(
            isinstance(k, str) and k.startswith("cam") and isinstance(v, dict) and "intrinsics" in v
            for k, v in y.items()
        ):
            return _kalibr(p, y, camera)
    except (AttributeError, TypeError, KeyError) as exc:
        raise _err(p, f"malformed calibration ({type(exc).__name__}: {exc})") from exc
    raise _err(
        p,
        "unknown calibration format (expected ROS camera_info, OpenCV FileStorage, camodocal/VINS or Kalibr camchain)",
    )
