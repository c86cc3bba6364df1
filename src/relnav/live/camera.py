"""``relnav live --vision camera:SRC``: frames detected and measured by :mod:`relnav.vision` in a separate process.

A thread would share the interpreter lock with the bridge's IMU path, so detection runs in a child process:

* a grabber thread in the child reads frames (OpenCV ``VideoCapture``: a device index, a video file, an RTSP or
  GStreamer URL) into a bounded deque that drops the *oldest* frame (the detector always works on the newest);
  each frame is stamped on grab with the bridge's clock (same epoch base and system-wide monotonic clock);
* the child detects and measures each frame (the previous normal as the ambiguity prior) and puts the result on
  a bounded queue to the bridge; when that queue is full the oldest result is dropped;
* the bridge drains the queue each loop iteration (:meth:`CameraProcess.poll`) and fuses each detection at its
  capture time.

Frames dropped (by the deque or the queue) are counted in :attr:`CameraProcess.dropped`.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from typing import Any

import numpy as np

from .convert import VisionSample

#: frames held between the grabber and the detector (older ones dropped)
FRAME_QUEUE = 2
#: detections held between the child and the bridge (older ones dropped)
RESULT_QUEUE = 8
#: images for the live view (``--foxglove``): one every this long [us], at most two waiting
IMAGE_PERIOD_US = 200_000


def _open_source(src: str) -> Any:
    import cv2

    cap = cv2.VideoCapture(int(src)) if src.isdigit() else cv2.VideoCapture(src)
    if not cap.isOpened():
        return None
    return cap


def _send_image(q: Any, t_us: int, img: Any, pts: Any) -> None:
    """JPEG of the frame with its detected corners to the bridge (dropped when the bridge is behind)."""
    import cv2

    ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 70])
    if not ok:
        return
    try:
        q.put_nowait((t_us, jpg.tobytes(), np.asarray(pts, float).reshape(-1, 2).tolist()))
    except queue.Full:
        pass


def _is_file(src: str) -> bool:
    return not src.isdigit() and "://" not in src and "!" not in src  # not a device, URL or GStreamer pipeline


#: the camera process's nice increment (lower priority than the bridge's IMU path)
CAMERA_NICE = 10


def _child(
    src: str, live_map: Any, clock: tuple[int, int], out: Any, dropped: Any, stop: Any, images: Any = None
) -> None:
    import collections
    import os
    import threading

    # detection must never hold the IMU path: where the cores are short (a companion with 2), the scheduler
    # favours the bridge over this process and its threads (a nice value is per thread on Linux: set before any
    # is started), and OpenCV's own worker threads are not multiplied on top of the bridge
    try:
        os.nice(CAMERA_NICE)
    except (OSError, AttributeError):  # not permitted or not available: run at the same priority
        pass
    from ..logs.reader import _camera_and_pad
    from ..vision import detect, measure
    from .bridge import BridgeClock

    from .._jit import ensure_compiled

    bc = BridgeClock(*clock)
    try:
        cam, pad = _camera_and_pad(live_map.log_map)
    except Exception as e:  # noqa: BLE001 - reported to the bridge as one line (InputError, ConfigError, OSError)
        out.put(("error", str(e)))
        return
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # reported by _open_source below
        pass
    ensure_compiled(None, offline=False, streaming=False, vision=True)  # before the first frame, not on it
    cap = _open_source(src)
    if cap is None:
        out.put(("error", f"cannot open the camera source {src!r}"))
        return
    out.put(("ready", None))
    frames: collections.deque[tuple[int, Any]] = collections.deque(maxlen=FRAME_QUEUE)
    ready = threading.Event()
    done = threading.Event()

    # a video file is played at its own frame rate (a device or a stream paces itself)
    import time

    fps = float(cap.get(5)) if _is_file(src) else 0.0  # cv2.CAP_PROP_FPS
    period = 1.0 / fps if fps > 0 else 0.0

    def grab() -> None:
        t_next = time.monotonic()
        while not stop.is_set():
            if period:
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
            ok, img = cap.read()
            t_us = bc.us()
            if not ok:
                break
            if len(frames) == frames.maxlen:
                with dropped.get_lock():
                    dropped.value += 1
            frames.append((t_us, img))
            ready.set()
        done.set()
        ready.set()

    th = threading.Thread(target=grab, daemon=True)
    th.start()
    prior = None
    next_image = 0
    while not stop.is_set():
        ready.wait(0.1)
        ready.clear()
        while frames:
            t_us, img = frames.popleft()
            pts, ids = detect(img, pad)
            if images is not None and t_us >= next_image:  # the live view's image, a few per second
                next_image = t_us + IMAGE_PERIOD_US
                _send_image(images, t_us, img, pts)
            vm = measure(cam, pad, pts, ids, prior)
            if vm.normal is not None:
                prior = vm.normal
            if vm.bearing is None:
                continue
            sb = None if vm.bearing_cov is None else float(np.sqrt(max(np.trace(vm.bearing_cov) / 2.0, 0.0)))
            res = (t_us, np.asarray(vm.bearing, float), None if vm.normal is None else np.asarray(vm.normal, float),
                   vm.range, sb, vm.range_sigma)  # fmt: skip
            try:
                out.put_nowait(("ok", res))
            except queue.Full:
                try:
                    out.get_nowait()
                    with dropped.get_lock():
                        dropped.value += 1
                except queue.Empty:
                    pass
                try:
                    out.put_nowait(("ok", res))
                except queue.Full:
                    pass
        if done.is_set() and not frames:
            break
    cap.release()
    out.put(("end", None))


class CameraProcess:
    """The camera child process and its bounded result queue."""

    def __init__(self, src: str, live_map: Any, clock: Any, *, images: bool = False) -> None:
        from ..errors import InputError

        try:
            import cv2  # noqa: F401
        except ImportError:
            raise InputError(
                "--vision camera:SRC needs OpenCV: pip install 'relnav[vision]'", where="--vision"
            ) from None
        if live_map.log_map.camera.file is None or live_map.log_map.pad.layout is None:
            raise InputError("--vision camera:SRC needs a --map with [camera] file and [pad] layout", where="--map")
        ctx = mp.get_context("spawn")
        self._q = ctx.Queue(maxsize=RESULT_QUEUE)
        self._dropped = ctx.Value("i", 0)
        self._stop = ctx.Event()
        self._images = ctx.Queue(maxsize=2) if images else None
        self._p = ctx.Process(
            target=_child,
            args=(src, live_map, (clock.base_ns, clock.mono0_ns), self._q, self._dropped, self._stop, self._images),
            daemon=True,
        )
        self.error: str | None = None
        self.ended = False

    def start(self, timeout: float = 120.0) -> None:
        """Start the child and wait until it is ready to grab (its kernels compiled or loaded, the source open);
        InputError if it fails."""
        from ..errors import InputError

        self._p.start()
        try:
            kind, res = self._q.get(timeout=timeout)
        except queue.Empty:
            self.stop()
            raise InputError(f"the camera process did not start within {timeout:g} s", where="--vision") from None
        if kind == "error":
            self.stop()
            raise InputError(str(res), where="--vision")

    @property
    def dropped(self) -> int:
        return int(self._dropped.value)

    def poll(self) -> list[VisionSample]:
        out: list[VisionSample] = []
        while True:
            try:
                kind, res = self._q.get_nowait()
            except (queue.Empty, OSError, EOFError, ValueError):
                return out
            if kind == "error":
                self.error = str(res)
            elif kind == "end":
                self.ended = True
            else:
                t_us, b, n, r, sb, sr = res
                out.append(VisionSample(int(t_us), b, n, None if r is None else float(r), sb,
                                        None if sr is None else float(sr)))  # fmt: skip

    def images(self) -> list[tuple[int, bytes, list[list[float]]]]:
        """``(t_us, JPEG bytes, corners [[u, v], ...])`` of the frames sent for the live view since the last call."""
        out: list[tuple[int, bytes, list[list[float]]]] = []
        while self._images is not None:
            try:
                out.append(self._images.get_nowait())
            except (queue.Empty, OSError, EOFError, ValueError):
                break
        return out

    def stop(self) -> None:
        self._stop.set()
        self._p.join(timeout=2.0)
        if self._p.is_alive():
            self._p.terminate()
            self._p.join(timeout=1.0)
