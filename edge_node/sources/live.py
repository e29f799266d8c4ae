"""Live frame sources: cameras, RGB-D devices, and a replay paced like a camera.

A live source is not a :class:`~edge_node.sources.base.FrameSource`: it has no length and no
random access, frames arrive when the device delivers them, and a consumer that falls behind
loses frames rather than queueing them (a 30 Hz camera does not wait). So a live source is read
with :meth:`LiveSource.read` (or iterated) and counts what it dropped in ``frames_dropped``.

* :class:`OpenCVCameraSource` — any camera OpenCV's ``VideoCapture`` opens (webcams, V4L2,
  video files, RTSP URLs). **Colour only**: ``VideoCapture`` delivers no depth, so each frame's
  ``depth_m`` is all zeros ("no depth") and ``has_depth`` is False. The edge pipeline cannot
  reconstruct from such frames (it tracks and fuses depth); use it for colour pipelines, or pair
  it with a depth stream.
* :class:`RealSenseSource` (Intel RealSense through ``pyrealsense2``) and :class:`AzureKinectSource`
  (``pyk4a``) — colour plus depth registered to colour, in metres. Without the vendor package,
  or without a device, opening raises :class:`~edge_node.sources.base.SourceError` saying which.
* :class:`PacedReplaySource` — plays a recorded :class:`FrameSource` (a TUM folder, the renderer)
  at its recorded timestamps (times ``rate``), dropping the frames whose time has passed when the
  consumer asks late: the edge sees what a live camera would give it.

:func:`open_live` opens one from a spec: ``camera:0``, ``camera:/dev/video2``, ``realsense``,
``k4a``, ``replay:PATH`` or ``replay:PATH@RATE``.
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from .base import FrameSource, Intrinsics, RGBDFrame, SourceError, open_source

__all__ = [
    "LIVE_SOURCE_NAMES",
    "AzureKinectSource",
    "LiveSource",
    "OpenCVCameraSource",
    "PacedReplaySource",
    "RealSenseSource",
    "is_live_spec",
    "open_live",
    "replay_recording",
]

# Spec names :func:`open_live` opens (``name`` or ``name:argument``).
LIVE_SOURCE_NAMES = ("camera", "realsense", "k4a", "replay")


def is_live_spec(spec: object) -> bool:
    """Whether ``spec`` names a live source (``camera:0``, ``realsense``, ``k4a``, ``replay:PATH``)."""
    return str(spec).partition(":")[0] in LIVE_SOURCE_NAMES


def replay_recording(spec: str) -> tuple[str, float]:
    """The recording and rate of a ``replay:PATH[@RATE]`` spec; SourceError for a malformed one."""
    name, _, arg = str(spec).partition(":")
    if name != "replay" or not arg:
        raise SourceError(f"expected replay:PATH or replay:PATH@RATE, got {spec!r}")
    path, at, rate = arg.rpartition("@") if "@" in arg else (arg, "", "")
    try:
        value = float(rate) if at else 1.0
    except ValueError:
        raise SourceError(f"replay rate must be a number, got {rate!r} in {spec!r}") from None
    if not (np.isfinite(value) and value > 0):  # (found here, before a run starts its services)
        raise SourceError(f"replay rate must be a positive number, got {rate!r} in {spec!r}")
    return path, value


class LiveSource(ABC):
    """A stream of frames in real time; ``read()`` returns the next one, ``None`` at the end."""

    frames_delivered: int = 0
    frames_dropped: int = 0
    #: Whether opening it again starts the same frames again (a replay from its recording's first
    #: frame, with the recording's indices), rather than new frames numbered from 0 (a camera).
    repeats_on_restart: bool = False

    @property
    @abstractmethod
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the delivered frames (of the colour camera, depth registered to it)."""

    @property
    @abstractmethod
    def fps_hz(self) -> float:
        """The rate the device (or recording) delivers frames at."""

    @property
    def has_depth(self) -> bool:
        """Whether frames carry measured depth (False: ``depth_m`` is all zeros)."""
        return True

    @abstractmethod
    def read(self) -> RGBDFrame | None:
        """Block until the next frame; ``None`` when the stream has ended."""

    def close(self) -> None:  # noqa: B027 - most sources hold nothing to release
        """Release the device (idempotent)."""

    def stats(self) -> dict[str, Any]:
        """Counters for the edge's report (``frames_dropped`` by the source)."""
        return {"frames_delivered": self.frames_delivered, "frames_dropped": self.frames_dropped}

    def __iter__(self) -> Iterator[RGBDFrame]:
        while (f := self.read()) is not None:
            yield f

    def __enter__(self) -> LiveSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _default_intrinsics(width: int, height: int) -> Intrinsics:
    # A 60-degree horizontal field of view: typical of webcams; pass real intrinsics when known.
    f = 0.5 * width / np.tan(np.radians(30.0))
    return Intrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


class OpenCVCameraSource(LiveSource):
    """Colour frames from ``cv2.VideoCapture`` (no depth: see the module docstring)."""

    def __init__(
        self,
        device: int | str = 0,
        *,
        width: int | None = None,
        height: int | None = None,
        fps_hz: float | None = None,
        intrinsics: Intrinsics | None = None,
        max_frames: int | None = None,
        capture: Any = None,
    ) -> None:
        import cv2

        self._cap = capture if capture is not None else cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise SourceError(f"cannot open camera {device!r} with OpenCV VideoCapture (no such device?)")
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
        if fps_hz:
            self._cap.set(cv2.CAP_PROP_FPS, float(fps_hz))
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            self._cap.release()
            raise SourceError(f"camera {device!r} opened but delivered no frame")
        h, w = bgr.shape[:2]
        self._first: np.ndarray | None = bgr
        self._intr = intrinsics or _default_intrinsics(w, h)
        if (self._intr.width, self._intr.height) != (w, h):
            raise SourceError(
                f"camera {device!r} delivers {w}x{h}, "
                f"intrinsics are for {self._intr.width}x{self._intr.height}"
            )
        rate = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._fps = float(fps_hz or (rate if rate > 0 else 30.0))
        self._max = max_frames
        self._t0 = time.monotonic()
        self._device = device

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    @property
    def fps_hz(self) -> float:
        return self._fps

    @property
    def has_depth(self) -> bool:
        return False

    def read(self) -> RGBDFrame | None:
        import cv2

        if self._cap is None or (self._max is not None and self.frames_delivered >= self._max):
            return None
        if self._first is not None:
            bgr, self._first = self._first, None
        else:
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                return None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        f = RGBDFrame(
            self.frames_delivered, time.monotonic() - self._t0, rgb, np.zeros((h, w), np.float32), self._intr
        )
        self.frames_delivered += 1
        return f

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def _vendor(module: str, package: str, device: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise SourceError(
            f"{device} needs the vendor package '{package}' (pip install {package}), "
            f"which is not installed: {e}"
        ) from None


class RealSenseSource(LiveSource):
    """Intel RealSense colour + depth (aligned to colour) through ``pyrealsense2``."""

    def __init__(
        self, width: int = 640, height: int = 480, fps_hz: int = 30, serial: str | None = None
    ) -> None:
        rs = _vendor("pyrealsense2", "pyrealsense2", "an Intel RealSense camera")
        self._rs = rs
        if len(rs.context().query_devices()) == 0:
            raise SourceError("pyrealsense2 is installed but no RealSense device is connected")
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps_hz)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps_hz)
        self._pipe = rs.pipeline()
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as e:
            raise SourceError(f"RealSense device would not start {width}x{height}@{fps_hz}: {e}") from None
        self._scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)
        vi = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intr = Intrinsics(vi.width, vi.height, vi.fx, vi.fy, vi.ppx, vi.ppy)
        self._fps = float(fps_hz)
        self._last_number: int | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    @property
    def fps_hz(self) -> float:
        return self._fps

    def read(self) -> RGBDFrame | None:
        if self._pipe is None:
            return None
        frames = self._align.process(self._pipe.wait_for_frames())
        c, d = frames.get_color_frame(), frames.get_depth_frame()
        n = int(c.get_frame_number())
        if self._last_number is not None and n > self._last_number + 1:
            self.frames_dropped += n - self._last_number - 1  # the device moved on meanwhile
        self._last_number = n
        depth = np.asanyarray(d.get_data()).astype(np.float32) * np.float32(self._scale_m)
        f = RGBDFrame(
            self.frames_delivered,
            float(c.get_timestamp()) / 1e3,
            np.ascontiguousarray(np.asanyarray(c.get_data())),
            depth,
            self._intr,
        )
        self.frames_delivered += 1
        return f

    def close(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None


class AzureKinectSource(LiveSource):
    """Azure Kinect colour + depth transformed to the colour camera, through ``pyk4a``."""

    def __init__(self, device_id: int = 0) -> None:
        k4a = _vendor("pyk4a", "pyk4a", "an Azure Kinect camera")
        try:
            if k4a.connected_device_count() == 0:
                raise SourceError("pyk4a is installed but no Azure Kinect device is connected")
            self._k = k4a.PyK4A(
                k4a.Config(
                    color_resolution=k4a.ColorResolution.RES_720P,
                    depth_mode=k4a.DepthMode.NFOV_UNBINNED,
                    synchronized_images_only=True,
                ),
                device_id=device_id,
            )
            self._k.start()
        except SourceError:
            raise
        except Exception as e:  # the SDK raises its own exception types
            raise SourceError(f"Azure Kinect device {device_id} would not start: {e}") from None
        M = np.asarray(self._k.calibration.get_camera_matrix(k4a.CalibrationType.COLOR), np.float64)
        cap = self._k.get_capture()
        h, w = cap.color.shape[:2]
        self._intr = Intrinsics(w, h, M[0, 0], M[1, 1], M[0, 2], M[1, 2])
        self._pending: Any = cap

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    @property
    def fps_hz(self) -> float:
        return 30.0

    def read(self) -> RGBDFrame | None:
        if self._k is None:
            return None
        cap, self._pending = (
            (self._pending, None) if self._pending is not None else (self._k.get_capture(), None)
        )
        rgb = np.ascontiguousarray(cap.color[..., 2::-1])  # BGRA -> RGB
        depth = cap.transformed_depth.astype(np.float32) * np.float32(1e-3)
        f = RGBDFrame(self.frames_delivered, float(cap.color_timestamp_usec) / 1e6, rgb, depth, self._intr)
        self.frames_delivered += 1
        return f

    def close(self) -> None:
        if self._k is not None:
            self._k.stop()
            self._k = None


class PacedReplaySource(LiveSource):
    """A recorded source played at its timestamps; late reads drop the frames already past.

    Frame ``i`` is due at ``t_start + (timestamp_i - timestamp_0) / rate``. ``read()`` returns the
    newest frame that is due (sleeping until the next one is due if none is), and counts the due
    frames it jumped over in ``frames_dropped``: a consumer slower than the recording sees every
    k-th frame, as it would from a camera. ``clock``/``sleep`` are injectable for tests.
    """

    repeats_on_restart = True

    def __init__(
        self,
        source: FrameSource,
        rate: float = 1.0,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (np.isfinite(rate) and rate > 0):
            raise SourceError(f"replay rate must be a positive number, got {rate!r}")
        if len(source) == 0:
            raise SourceError("replay source has no frames")
        self.source = source
        self.rate = float(rate)
        self._clock, self._sleep = clock, sleep
        # Recorded timestamps without decoding images: the ground truth's, when it covers every
        # frame; else the nominal rate.
        ts, _ = source.ground_truth()
        if len(ts) != len(source):
            ts = np.arange(len(source)) / float(source.fps_hz)
        ts = np.asarray(ts, np.float64)
        if np.any(np.diff(ts) < 0):
            raise SourceError("replay source timestamps are not in order")
        self._due_s = (ts - ts[0]) / self.rate
        self._next = 0
        self._t0: float | None = None

    @property
    def intrinsics(self) -> Intrinsics:
        return self.source.intrinsics

    @property
    def fps_hz(self) -> float:
        return float(self.source.fps_hz) * self.rate

    def read(self) -> RGBDFrame | None:
        n = len(self._due_s)
        if self._next >= n:
            return None
        if self._t0 is None:
            self._t0 = self._clock()
        now = self._clock() - self._t0
        # The newest frame already due; frames between the last delivered and it are dropped.
        due = int(np.searchsorted(self._due_s, now, side="right")) - 1
        if due >= self._next:
            self.frames_dropped += due - self._next
            i = due
        else:
            i = self._next
            wait = self._due_s[i] - now
            if wait > 0:
                self._sleep(wait)
        self._next = i + 1
        self.frames_delivered += 1
        return self.source.frame(i)


def open_live(spec: str, *, source_kwargs: dict[str, Any] | None = None, **kwargs: Any) -> LiveSource:
    """A live source from a spec (see the module docstring); SourceError for an unknown one.

    ``source_kwargs`` (``start``, ``stop``, ``stride``) select the part of a replayed recording;
    the other keyword arguments go to the live source.
    """
    name, _, arg = str(spec).partition(":")
    if name == "camera":
        dev: int | str = int(arg) if arg.isdigit() else (arg or 0)
        return OpenCVCameraSource(dev, **kwargs)
    if name == "realsense":
        return RealSenseSource(**kwargs)
    if name == "k4a":
        return AzureKinectSource(**kwargs)
    if name == "replay":
        if not arg:
            raise SourceError("replay needs a source: replay:PATH or replay:PATH@RATE")
        path, rate = replay_recording(spec)
        return PacedReplaySource(open_source(path, **(source_kwargs or {})), rate, **kwargs)
    raise SourceError(
        f"unknown live source {spec!r}; expected camera:N, realsense, k4a or replay:PATH[@RATE]"
    )
