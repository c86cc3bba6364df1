"""``relnav live --foxglove PORT``: the live view through the foxglove SDK's WebSocket server.

Channels (open ``ws://HOST:PORT`` in Foxglove):

* ``/relnav/pose`` (``foxglove.PoseInFrame``, frame ``pad``): the UAV in the pad frame T, position
  ``R xi`` (the relative position rotated into T) and orientation ``R`` (B -> T);
* ``/relnav/estimate`` (JSON): ``t``, ``xi``, ``v``, ``R``, the diagonal of ``P`` and the one-sigma position;
* ``/relnav/health`` (JSON): valid, sigma position and tilt, observability, fused and rejected counts;
* with ``--vision camera:SRC``: ``/relnav/camera`` (``foxglove.CompressedImage``, JPEG, 5 per second) and
  ``/relnav/detections`` (``foxglove.ImageAnnotations``: the detected marker corners).

The SDK is optional (the ``live`` extra): without it ``--foxglove`` is a clear error.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import InputError
from .record import matrix_to_quat_wxyz


class LiveView:
    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        try:
            import foxglove
            from foxglove.channels import PoseInFrameChannel
        except ImportError:
            raise InputError(
                "--foxglove needs the foxglove SDK: pip install 'relnav[live]' (foxglove-sdk)", where="--foxglove"
            ) from None
        try:
            self._server = foxglove.start_server(name="relnav live", host=host, port=port)
        except Exception as e:  # noqa: BLE001 - the SDK's own error types (port in use, ...): one clear line
            raise InputError(f"cannot serve the live view: {e}", where=f"--foxglove {port}") from None
        self._pose = PoseInFrameChannel("/relnav/pose")
        self._est = foxglove.Channel("/relnav/estimate", message_encoding="json")
        self._health = foxglove.Channel("/relnav/health", message_encoding="json")
        self._m = __import__("foxglove.messages", fromlist=["PoseInFrame"])
        self._image: Any = None
        self._annotations: Any = None

    def publish_image(self, t_us: int, jpeg: bytes, corners: list[list[float]]) -> None:
        """The camera frame (``/relnav/camera``, JPEG) and its detected marker corners
        (``/relnav/detections``, points on the image)."""
        from foxglove.channels import CompressedImageChannel, ImageAnnotationsChannel

        m = self._m
        if self._image is None:
            self._image = CompressedImageChannel("/relnav/camera")
            self._annotations = ImageAnnotationsChannel("/relnav/detections")
        ts = m.Timestamp(sec=int(t_us // 1_000_000), nsec=int(t_us % 1_000_000) * 1000)
        self._image.log(m.CompressedImage(timestamp=ts, frame_id="camera", data=jpeg, format="jpeg"),
                        log_time=int(t_us) * 1000)  # fmt: skip
        pts = [m.Point2(x=float(u) + 0.5, y=float(v) + 0.5) for u, v in corners]  # pixel centres -> corner origin
        ann = m.PointsAnnotation(
            timestamp=ts,
            type=m.PointsAnnotationType.Points,
            points=pts,
            outline_color=m.Color(r=0.1, g=1.0, b=0.2, a=1.0),
            thickness=6.0,
        )
        self._annotations.log(m.ImageAnnotations(points=[ann]), log_time=int(t_us) * 1000)

    def publish(self, t_us: int, est: Any, st: Any) -> None:
        m = self._m
        R = np.asarray(est.R, float)
        p = R @ np.asarray(est.xi, float)
        w, x, y, z = matrix_to_quat_wxyz(R)
        ts = m.Timestamp(sec=int(t_us // 1_000_000), nsec=int(t_us % 1_000_000) * 1000)
        self._pose.log(
            m.PoseInFrame(
                timestamp=ts,
                frame_id="pad",
                pose=m.Pose(
                    position=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    orientation=m.Quaternion(x=x, y=y, z=z, w=w),
                ),
            ),
            log_time=int(t_us) * 1000,
        )
        P = np.asarray(est.P, float)
        self._est.log(
            {
                "t_us": int(t_us),
                "xi": [float(v) for v in est.xi],
                "v": [float(v) for v in est.v],
                "R": [float(v) for v in R.ravel()],
                "P_diag": [float(v) for v in np.diagonal(P)],
                "sigma_position": float(st.sigma_position),
            },
            log_time=int(t_us) * 1000,
        )
        obs = st.observable
        self._health.log(
            {
                "valid": bool(st.valid),
                "sigma_position": float(st.sigma_position),
                "sigma_tilt_deg": float(st.sigma_tilt_deg),
                "observable_range": None if obs is None else obs.range,
                "observable_yaw": None if obs is None else obs.yaw,
                "n_fused_bearing": int(st.n_fused_bearing),
                "n_fused_normal": int(st.n_fused_normal),
                "rejected": {k: int(v) for k, v in st.rejected.items()},
            },
            log_time=int(t_us) * 1000,
        )

    def close(self) -> None:
        try:
            self._server.stop()
        except Exception:  # noqa: BLE001 - stopping a server that already went away must not fail the exit
            pass
