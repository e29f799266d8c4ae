"""Live sources: the OpenCV camera, vendor RGB-D devices, and the paced replay that drops frames."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from edge_node.sources import (
    FrameSource,
    Intrinsics,
    RGBDFrame,
    SourceError,
)
from edge_node.sources.live import (
    AzureKinectSource,
    OpenCVCameraSource,
    PacedReplaySource,
    RealSenseSource,
    open_live,
)


class _Blank(FrameSource):
    """30 tiny frames at 30 Hz without rendering anything (the replay only paces them)."""

    K = Intrinsics(8, 6, 10.0, 10.0, 3.5, 2.5)

    def __init__(self, n: int = 30, fps_hz: float = 30.0) -> None:
        self.n, self._fps = n, fps_hz

    @property
    def intrinsics(self) -> Intrinsics:
        return self.K

    @property
    def fps_hz(self) -> float:
        return self._fps

    @property
    def has_ground_truth(self) -> bool:
        return False

    def __len__(self) -> int:
        return self.n

    def frame(self, i: int) -> RGBDFrame:
        i = self._check_index(i)
        return RGBDFrame(
            i, i / self._fps, np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.float32), self.K
        )

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(0), np.zeros((0, 4, 4))


@pytest.fixture(scope="module")
def seq() -> FrameSource:
    return _Blank()


class FakeClock:
    """A clock that only moves when the consumer sleeps or works (no real waiting in tests)."""

    def __init__(self) -> None:
        self.t = 100.0
        self.slept = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0
        self.t += s
        self.slept += s


def test_replay_keeps_pace_with_a_fast_consumer(seq: FrameSource) -> None:
    clk = FakeClock()
    rp = PacedReplaySource(seq, clock=clk, sleep=clk.sleep)
    got = [f.index for f in rp]
    assert got == list(range(30)) and rp.frames_dropped == 0 and rp.frames_delivered == 30
    assert clk.slept == pytest.approx(29 / 30)  # waited for each frame's recorded time
    assert rp.read() is None


def test_replay_drops_frames_for_a_slow_consumer(seq: FrameSource) -> None:
    clk = FakeClock()
    rp = PacedReplaySource(seq, clock=clk, sleep=clk.sleep)
    got = []
    while (f := rp.read()) is not None:
        got.append(f.index)
        clk.t += 0.1  # the consumer takes 100 ms a frame: a third of the camera's rate
    assert rp.frames_dropped > 0
    assert rp.frames_delivered + rp.frames_dropped == 30
    assert got == sorted(got) and got[0] == 0
    # Each read gets the newest frame already due: about every third frame.
    assert np.all(np.diff(got) >= 2) and len(got) in range(9, 12)
    assert rp.stats() == {"frames_delivered": len(got), "frames_dropped": 30 - len(got)}


def test_replay_rate_and_errors(seq: FrameSource) -> None:
    clk = FakeClock()
    fast = PacedReplaySource(seq, rate=2.0, clock=clk, sleep=clk.sleep)
    assert fast.fps_hz == 60.0
    list(fast)
    assert clk.slept == pytest.approx(29 / 60)
    with pytest.raises(SourceError, match="rate"):
        PacedReplaySource(seq, rate=0.0)
    with pytest.raises(SourceError, match="replay needs a source"):
        open_live("replay:")
    with pytest.raises(SourceError, match="unknown live source"):
        open_live("webcam")


def test_replay_from_a_spec(tmp_path) -> None:
    from edge_node.sources import write_tum_folder

    src = _Blank(5)
    folder = tmp_path / "seq"
    write_tum_folder(folder, [src.frame(i) for i in range(5)])
    rp = open_live(f"replay:{folder}@4")
    assert isinstance(rp, PacedReplaySource) and rp.rate == 4.0 and rp.intrinsics == src.intrinsics
    got = [f.index for f in rp]  # real clock: reading PNGs may be slower than 120 Hz
    assert got[0] == 0 and got[-1] == 4 and got == sorted(set(got))
    assert len(got) + rp.frames_dropped == 5


class _FakeCapture:
    """Stands in for cv2.VideoCapture (no camera on a build machine)."""

    def __init__(self, frames: int, opened: bool = True) -> None:
        self.left, self.opened, self.released = frames, opened, False

    def isOpened(self) -> bool:
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        return True

    def get(self, prop: int) -> float:
        return 25.0

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.left == 0:
            return False, None
        self.left -= 1
        bgr = np.zeros((24, 32, 3), np.uint8)
        bgr[..., 0] = 255  # blue in BGR
        return True, bgr

    def release(self) -> None:
        self.released = True


def test_opencv_camera_delivers_colour_without_depth() -> None:
    cap = _FakeCapture(3)
    cam = OpenCVCameraSource(0, capture=cap)
    assert not cam.has_depth and cam.fps_hz == 25.0 and cam.intrinsics.width == 32
    frames = list(cam)
    assert len(frames) == 3
    assert np.all(frames[0].color[..., 2] == 255) and np.all(frames[0].color[..., 0] == 0)  # RGB now
    assert np.all(frames[0].depth_m == 0)  # VideoCapture has no depth: all "no depth"
    cam.close()
    assert cap.released


def test_opencv_camera_errors_name_the_device() -> None:
    with pytest.raises(SourceError, match="cannot open camera 7"):
        OpenCVCameraSource(7, capture=_FakeCapture(0, opened=False))
    with pytest.raises(SourceError, match="delivered no frame"):
        OpenCVCameraSource(0, capture=_FakeCapture(0))


def test_no_camera_device_raises_a_source_error() -> None:
    # A device index no machine has: OpenCV fails to open it, and says so as a SourceError.
    with pytest.raises(SourceError, match="cannot open camera"):
        open_live("camera:/dev/video-edgerecon-none")


@pytest.mark.parametrize(
    ("cls", "module"),
    [(RealSenseSource, "pyrealsense2"), (AzureKinectSource, "pyk4a")],
)
def test_rgbd_device_without_sdk_or_device_is_a_clear_error(cls: type, module: str) -> None:
    with pytest.raises(SourceError) as err:
        cls()
    msg = str(err.value)
    if importlib.util.find_spec(module) is None:
        assert f"pip install {module}" in msg and "not installed" in msg
    else:
        assert "no" in msg and "device" in msg.lower()
