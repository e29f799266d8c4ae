"""TUM RGB-D layout folders: reading them as a frame source, writing them, and TUM trajectories.

Layout (as in ``shared/data``): ``color/`` and ``depth/`` images (depth: 16-bit PNG, raw units of
1/``depth_scale`` m; 0 and 65535 mean "no depth"), ``associations.txt`` (``ts color ts depth``) or
``rgb.txt`` + ``depth.txt``, optional ``groundtruth.txt`` (``ts tx ty tz qx qy qz qw``,
camera-to-world), and ``intrinsics.json`` (``{width, height, fx, fy, cx, cy, depth_scale}``) or a
one-row ``intrinsics.txt`` (``fx fy cx cy width height [depth_scale]``).

Every problem with a folder is raised as a one-line :class:`SourceError` that names the file, so
that a broken dataset is fixed in one look rather than debugged downstream.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .base import FrameSource, Intrinsics, RGBDFrame, SourceError, register_source, resolve_slice

__all__ = [
    "TUM_FR1_DEPTH_SCALE",
    "TUM_FR1_INTRINSICS",
    "TumFolderSource",
    "read_tum_trajectory",
    "write_tum_folder",
    "write_tum_trajectory",
]

#: Freiburg 1 Kinect defaults, used (with a warning) when a folder has no intrinsics file.
TUM_FR1_INTRINSICS = Intrinsics(width=640, height=480, fx=517.3, fy=516.5, cx=318.6, cy=255.3)
TUM_FR1_DEPTH_SCALE = 5000.0
_MAX_DT_S = 0.02
_INVALID_RAW = 65535


# ----------------------------------------------------------------------------- trajectories


def _rotation_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat()  # scipy is scalar-last: (x, y, z, w), like TUM
    return np.where(q[..., 3:4] < 0, -q, q)  # one canonical sign (w ≥ 0) for diffable files


def _check_rotations(poses: np.ndarray, what: str) -> None:
    R = poses[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > 1e-4) | (det < 0))
    if len(bad):
        raise ValueError(
            f"{what}: pose {bad[0]} is not a rotation (|R·Rᵀ−I| = {err[bad[0]]:.2e}, det = {det[bad[0]]:.3f})"
        )
    if np.any(np.abs(poses[:, 3, :] - [0.0, 0.0, 0.0, 1.0]) > 1e-9):
        raise ValueError(f"{what}: the last row of every pose must be (0, 0, 0, 1)")


def write_tum_trajectory(path: str | os.PathLike[str], timestamps: np.ndarray, poses: np.ndarray) -> Path:
    """Write camera-to-world poses as a TUM trajectory (``ts tx ty tz qx qy qz qw`` per line).

    9 decimals keep a round trip within 1e-8 m and about 1e-8 rad.
    """
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or len(P) != len(ts):
        raise ValueError(f"need N timestamps and (N, 4, 4) poses, got {ts.shape} and {P.shape}")
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(P))):
        raise ValueError("timestamps and poses must be finite")
    _check_rotations(P, os.fspath(path))
    path = Path(path)
    lines = ["# timestamp tx ty tz qx qy qz qw  (camera-to-world)"]
    if len(P):
        q = _rotation_to_quat_xyzw(P[:, :3, :3])
        for t, T, qq in zip(ts, P, q, strict=True):
            lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *qq)))
    # Written whole, then renamed into place: a reader (an evaluation, a viewer) polling the
    # file while a run rewrites it never sees half of it.
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path


def read_tum_trajectory(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``(timestamps (N,), T_world_cam (N, 4, 4))``, sorted by time.

    Quaternions are normalised (files carry 7 digits); a zero quaternion is an error.
    """
    path = Path(path)
    rows = _read_table(path, min_cols=8)
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    try:
        data = np.array([[float(v) for v in row[:8]] for _, row in rows], dtype=np.float64)
    except ValueError:
        for lineno, row in rows:
            try:
                [float(v) for v in row[:8]]
            except ValueError:
                raise SourceError(
                    f"line {lineno}: expected 8 numbers 'ts tx ty tz qx qy qz qw'", path
                ) from None
        raise
    if not np.all(np.isfinite(data)):
        lineno = rows[int(np.flatnonzero(~np.all(np.isfinite(data), axis=1))[0])][0]
        raise SourceError(f"line {lineno}: non-finite value", path)
    norms = np.linalg.norm(data[:, 4:8], axis=1)
    if np.any(norms < 1e-6):
        lineno = rows[int(np.flatnonzero(norms < 1e-6)[0])][0]
        raise SourceError(f"line {lineno}: zero quaternion", path)
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    T = np.tile(np.eye(4), (len(data), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(data[:, 4:8] / norms[order, None]).as_matrix()
    T[:, :3, 3] = data[:, 1:4]
    return data[:, 0].copy(), T


def _poses_at(
    query_s: np.ndarray, gt_ts: np.ndarray, gt_T: np.ndarray, max_dt_s: float
) -> list[np.ndarray | None]:
    """Ground truth at each query time: interpolated between the bracketing samples when one lies
    within ``max_dt_s`` and they are at most 2·``max_dt_s`` apart (mocap at 100 Hz), else the
    nearest sample within ``max_dt_s``, else ``None``."""
    out: list[np.ndarray | None] = [None] * len(query_s)
    if len(gt_ts) == 0:
        return out
    rot = Rotation.from_matrix(gt_T[:, :3, :3])
    hi = np.searchsorted(gt_ts, query_s, side="left")
    for k, t in enumerate(query_s):
        j = int(hi[k])
        cand = [c for c in (j - 1, j) if 0 <= c < len(gt_ts)]
        near = min(cand, key=lambda c: abs(gt_ts[c] - t))
        if abs(gt_ts[near] - t) > max_dt_s:
            continue
        if abs(gt_ts[near] - t) < 1e-9 or not (0 < j < len(gt_ts)) or gt_ts[j] - gt_ts[j - 1] > 2 * max_dt_s:
            out[k] = gt_T[near].copy()
            continue
        t0, t1 = gt_ts[j - 1], gt_ts[j]
        a = (t - t0) / (t1 - t0)
        T = np.eye(4)
        T[:3, :3] = Slerp([0.0, 1.0], rot[[j - 1, j]])([a]).as_matrix()[0]
        T[:3, 3] = (1 - a) * gt_T[j - 1, :3, 3] + a * gt_T[j, :3, 3]
        out[k] = T
    return out


# ----------------------------------------------------------------------------- file helpers


def _read_table(path: Path, min_cols: int) -> list[tuple[int, list[str]]]:
    """Non-comment, non-blank rows of a whitespace table as ``(line number, fields)``."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SourceError("file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"cannot read: {exc}", path) from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < min_cols:
            raise SourceError(f"line {lineno}: expected at least {min_cols} columns, got {len(fields)}", path)
        rows.append((lineno, fields))
    return rows


def _float(value: str, path: Path, lineno: int, what: str) -> float:
    try:
        out = float(value)
    except ValueError:
        raise SourceError(f"line {lineno}: {what} {value!r} is not a number", path) from None
    if not math.isfinite(out):
        raise SourceError(f"line {lineno}: {what} is not finite", path)
    return out


def _associate(
    rgb: list[tuple[float, str]], depth: list[tuple[float, str]], max_dt_s: float
) -> list[tuple[float, str, str]]:
    """One-to-one colour/depth pairs by nearest timestamp within ``max_dt_s`` (as TUM's associate.py:
    closest pairs first, each image used once), in colour-time order."""
    if not rgb or not depth:
        return []
    d_ts = np.array([t for t, _ in depth])
    order = np.argsort(d_ts)
    d_sorted = d_ts[order]
    candidates = []
    for i, (t, _) in enumerate(rgb):
        lo = np.searchsorted(d_sorted, t - max_dt_s, side="left")
        hi = np.searchsorted(d_sorted, t + max_dt_s, side="right")
        candidates.extend((abs(d_sorted[k] - t), i, int(order[k])) for k in range(lo, hi))
    candidates.sort()
    used_rgb: set[int] = set()
    used_depth: set[int] = set()
    pairs = []
    for _, i, j in candidates:
        if i in used_rgb or j in used_depth:
            continue
        used_rgb.add(i)
        used_depth.add(j)
        pairs.append((rgb[i][0], rgb[i][1], depth[j][1]))
    pairs.sort(key=lambda p: p[0])
    return pairs


def _load_intrinsics(folder: Path) -> tuple[Intrinsics, float | None, Path | None]:
    """``(intrinsics, depth_scale or None, the file they came from or None for defaults)``."""
    json_path = folder / "intrinsics.json"
    txt_path = folder / "intrinsics.txt"
    if json_path.is_file():
        try:
            data = json.loads(json_path.read_text())
        except (OSError, ValueError) as exc:
            raise SourceError(f"invalid JSON: {exc}", json_path) from None
        if not isinstance(data, dict):
            raise SourceError(
                "expected a JSON object {width, height, fx, fy, cx, cy, depth_scale}", json_path
            )
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise SourceError(f"missing keys {missing}", json_path)
        try:
            values = {k: float(data[k]) for k in ("width", "height", "fx", "fy", "cx", "cy")}
            scale = float(data["depth_scale"]) if data.get("depth_scale") is not None else None
        except (TypeError, ValueError):
            raise SourceError("intrinsics values must be numbers", json_path) from None
        return _make_intrinsics(values, json_path), scale, json_path
    if txt_path.is_file():
        rows = _read_table(txt_path, min_cols=6)
        if not rows:
            raise SourceError("no intrinsics row 'fx fy cx cy width height [depth_scale]'", txt_path)
        lineno, row = rows[0]
        nums = [_float(v, txt_path, lineno, "value") for v in row[:7]]
        values = dict(zip(("fx", "fy", "cx", "cy", "width", "height"), nums[:6], strict=True))
        return _make_intrinsics(values, txt_path), (nums[6] if len(nums) > 6 else None), txt_path
    warnings.warn(
        f"{folder}: no intrinsics.json or intrinsics.txt; using TUM freiburg1 defaults "
        f"(640x480, fx=517.3, fy=516.5, cx=318.6, cy=255.3)",
        stacklevel=3,
    )
    return TUM_FR1_INTRINSICS, None, None


def _make_intrinsics(values: dict[str, float], path: Path) -> Intrinsics:
    w, h = values["width"], values["height"]
    if w != int(w) or h != int(h):
        raise SourceError(f"impossible intrinsics: image size {w}x{h} is not integral", path)
    try:
        return Intrinsics(int(w), int(h), values["fx"], values["fy"], values["cx"], values["cy"])
    except ValueError as exc:
        raise SourceError(f"impossible intrinsics: {exc}", path) from None


def _downsample_depth(depth_m: np.ndarray, k: int) -> np.ndarray:
    """k×k block mean of valid depths; blocks that straddle a depth edge (valid range > 5 % of the
    nearest depth) become invalid, because their mean would be a point on neither surface."""
    # k² strided views combined element-wise: several times faster than reducing over block axes.
    views = [depth_m[i::k, j::k] for i in range(k) for j in range(k)]
    count = np.zeros(views[0].shape, dtype=np.float32)
    total = np.zeros_like(count)
    big = np.zeros_like(count)
    small = np.full_like(count, np.inf)
    for view in views:
        valid = view > 0
        count += valid
        total += view
        np.maximum(big, view, out=big)
        np.minimum(small, np.where(valid, view, np.float32(np.inf)), out=small)
    mean = total / np.maximum(count, 1)
    ok = (count > 0) & (big - small <= 0.05 * small)
    return np.where(ok, mean, 0.0).astype(np.float32)


# ----------------------------------------------------------------------------- the source


@register_source("tum")
class TumFolderSource(FrameSource):
    """Frames of a TUM-layout folder.

    ``depth_scale`` (raw units per metre) overrides the folder's; ``max_depth_m`` drops farther
    depth. ``downsample`` (integer k) returns k-times smaller frames (colour area-averaged, depth
    block-averaged with edge blocks invalidated, intrinsics scaled to match), e.g. 320×240 from
    640×480 data. Frame ``index`` is the position in the folder's full list, timestamps are the
    colour images'.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        start: int = 0,
        stop: int | None = None,
        stride: int = 1,
        depth_scale: float | None = None,
        max_depth_m: float | None = None,
        *,
        downsample: int = 1,
        max_dt_s: float = _MAX_DT_S,
    ) -> None:
        self.path = Path(path).expanduser()
        if not self.path.is_dir():
            raise SourceError("no such folder" if not self.path.exists() else "not a folder", self.path)
        if isinstance(downsample, bool) or not isinstance(downsample, int) or downsample < 1:
            raise SourceError(f"downsample must be a positive integer, got {downsample!r}", self.path)
        if max_depth_m is not None and not (max_depth_m > 0):
            raise SourceError(f"max_depth_m must be positive, got {max_depth_m}", self.path)
        self.max_depth_m = max_depth_m
        self.downsample = downsample

        self._full_intrinsics, file_scale, self.intrinsics_path = _load_intrinsics(self.path)
        if depth_scale is not None:
            self.depth_scale = float(depth_scale)
        elif file_scale is not None:
            self.depth_scale = file_scale
        else:
            if self.intrinsics_path is not None:
                warnings.warn(
                    f"{self.intrinsics_path}: no depth_scale; assuming TUM's "
                    f"{TUM_FR1_DEPTH_SCALE:g} units per metre",
                    stacklevel=2,
                )
            self.depth_scale = TUM_FR1_DEPTH_SCALE
        if not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise SourceError(
                f"impossible depth_scale {self.depth_scale} (raw units per metre must be positive)",
                self.intrinsics_path or self.path,
            )
        K = self._full_intrinsics
        if K.width % downsample or K.height % downsample:
            raise SourceError(f"{K.width}x{K.height} is not divisible by downsample={downsample}", self.path)
        self._intrinsics = K.scaled(1.0 / downsample) if downsample > 1 else K

        self._all = self._read_lists(max_dt_s)
        try:
            self._indices = resolve_slice(len(self._all), start, stop, stride)
        except ValueError as exc:
            raise SourceError(str(exc), self.path) from None
        if not self._indices:
            raise SourceError(
                f"empty sequence: {len(self._all)} frames listed, none selected "
                f"(start={start}, stop={stop}, stride={stride})",
                self.path,
            )
        for idx in self._indices:
            for rel in self._all[idx][1:3]:
                if not (self.path / rel).is_file():
                    raise SourceError("image file not found", self.path / rel)
        self._slice = (start, stop, stride)

        gt_path = self.path / "groundtruth.txt"
        self.groundtruth_path = gt_path if gt_path.is_file() else None
        ts_all = np.array([row[0] for row in self._all])
        self._timestamps_s = ts_all
        if self.groundtruth_path is not None:
            gt_ts, gt_T = read_tum_trajectory(self.groundtruth_path)
            sel = np.asarray(self._indices)
            poses = _poses_at(ts_all[sel], gt_ts, gt_T, max_dt_s)
            self._gt: dict[int, np.ndarray] = {
                int(i): T for i, T in zip(sel, poses, strict=True) if T is not None
            }
            if len(sel) == len(ts_all) and not self._gt:  # the whole sequence (a part may have none)
                span = f"{gt_ts.min():.3f}..{gt_ts.max():.3f} s" if len(gt_ts) else "no rows"
                warnings.warn(
                    f"{self.groundtruth_path}: no frame has a ground-truth pose within {max_dt_s} s "
                    f"(it covers {span}, the frames {ts_all[sel].min():.3f}..{ts_all[sel].max():.3f} s): "
                    "scored without ground truth",
                    stacklevel=2,
                )
        else:
            self._gt = {}
        diffs = np.diff(ts_all)
        diffs = diffs[diffs > 0]
        # Timestamps carry 6 decimals, so 1/median(dt) is 30.0003 for 30 Hz data: round it.
        self._fps_hz = round(float(1.0 / np.median(diffs)), 2) if len(diffs) else 30.0
        self.frame(0)  # fail at open, not mid-run, on an unreadable first frame or a size mismatch

    @classmethod
    def from_spec(cls, argument: str | None, **kwargs: Any) -> TumFolderSource:
        if not argument:
            raise SourceError("the 'tum' source needs a folder: 'tum:/path/to/folder'")
        return cls(argument, **kwargs)

    @classmethod
    def accepts_path(cls, path: Path) -> bool:
        return path.is_dir() and ((path / "associations.txt").is_file() or (path / "rgb.txt").is_file())

    def _read_lists(self, max_dt_s: float) -> list[tuple[float, str, str]]:
        assoc = self.path / "associations.txt"
        if assoc.is_file():
            out = []
            for lineno, row in _read_table(assoc, min_cols=4):
                t = _float(row[0], assoc, lineno, "timestamp")
                _float(row[2], assoc, lineno, "timestamp")
                if out and t < out[-1][0]:  # (frames are taken in the order listed)
                    raise SourceError(
                        f"line {lineno}: timestamp {row[0]} is before the previous line's "
                        f"({out[-1][0]:.6f}): frames must be listed in time order",
                        assoc,
                    )
                out.append((t, row[1], row[3]))
            if not out:
                raise SourceError("empty sequence: no frames listed", assoc)
            return out
        rgb_path, depth_path = self.path / "rgb.txt", self.path / "depth.txt"
        for p in (rgb_path, depth_path):
            if not p.is_file():
                raise SourceError(
                    "file not found (a TUM folder needs associations.txt or rgb.txt + depth.txt)", p
                )
        rgb = [(_float(r[0], rgb_path, n, "timestamp"), r[1]) for n, r in _read_table(rgb_path, 2)]
        depth = [(_float(r[0], depth_path, n, "timestamp"), r[1]) for n, r in _read_table(depth_path, 2)]
        pairs = _associate(rgb, depth, max_dt_s)
        if not pairs:
            raise SourceError(
                f"empty sequence: no colour/depth pairs within {max_dt_s} s "
                f"({len(rgb)} colour, {len(depth)} depth)",
                rgb_path,
            )
        return pairs

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    @property
    def fps_hz(self) -> float:
        return self._fps_hz

    @property
    def has_ground_truth(self) -> bool:
        return bool(self._gt)

    def __len__(self) -> int:
        return len(self._indices)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray]:
        idx = [i for i in self._indices if i in self._gt]
        if not idx:
            return np.zeros(0), np.zeros((0, 4, 4))
        return self._timestamps_s[idx].copy(), np.stack([self._gt[i] for i in idx])

    def describe(self) -> dict[str, Any]:
        start, stop, stride = self._slice
        return {
            **super().describe(),
            "path": str(self.path),
            "depth_scale": self.depth_scale,
            "max_depth_m": self.max_depth_m,
            "downsample": self.downsample,
            "start": start,
            "stop": stop,
            "stride": stride,
        }

    def frame(self, i: int) -> RGBDFrame:
        index = self._indices[self._check_index(i)]
        ts, color_rel, depth_rel = self._all[index]
        color_path, depth_path = self.path / color_rel, self.path / depth_rel
        bgr = cv2.imread(str(color_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SourceError("cannot read colour image (missing or corrupt)", color_path)
        raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise SourceError("cannot read depth image (missing or corrupt)", depth_path)
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise SourceError(
                f"depth must be a single-channel 16-bit PNG, got {raw.dtype} with shape {raw.shape}",
                depth_path,
            )
        if raw.shape != bgr.shape[:2]:
            raise SourceError(
                f"depth is {raw.shape[1]}x{raw.shape[0]} but colour {color_path.name} "
                f"is {bgr.shape[1]}x{bgr.shape[0]}",
                depth_path,
            )
        K = self._full_intrinsics
        if raw.shape != (K.height, K.width):
            where = self.intrinsics_path or "the TUM freiburg1 default intrinsics"
            raise SourceError(
                f"image is {raw.shape[1]}x{raw.shape[0]} but {where} says {K.width}x{K.height}", color_path
            )
        depth = raw.astype(np.float32) / np.float32(self.depth_scale)
        depth[(raw == 0) | (raw == _INVALID_RAW)] = 0.0
        if self.max_depth_m is not None:
            depth[depth > self.max_depth_m] = 0.0
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        k = self.downsample
        if k > 1:
            rgb = cv2.resize(rgb, (K.width // k, K.height // k), interpolation=cv2.INTER_AREA)
            depth = _downsample_depth(depth, k)
        return RGBDFrame(
            index=int(index),
            timestamp_s=float(ts),
            color=np.ascontiguousarray(rgb),
            depth_m=depth,
            intrinsics=self._intrinsics,
            T_world_cam_gt=self._gt.get(index),
        )


# ----------------------------------------------------------------------------- writing


def write_tum_folder(
    out_dir: str | os.PathLike[str],
    frames: Iterable[RGBDFrame],
    *,
    depth_scale: float = 5000.0,
    fps_hz: float = 30.0,
    gt_mesh: Any = None,
    gt_mesh_full: Any = None,
) -> Path:
    """Write frames as a TUM-layout folder that :class:`TumFolderSource` reads back.

    Files: ``color/NNNNNN.png`` (lossless), ``depth/NNNNNN.png`` (uint16, ``depth_scale`` units per
    metre, 0 = no depth), ``rgb.txt``, ``depth.txt``, ``associations.txt``, ``groundtruth.txt``
    (frames with a pose), ``intrinsics.json`` + ``intrinsics.txt``, and ``gt_mesh.ply`` /
    ``gt_mesh_full.ply`` when meshes (legacy Open3D TriangleMesh) are given. ``fps_hz`` is the
    rate written to ``intrinsics.json`` for reference; timestamps are the frames' own.
    Depth that the scale cannot represent (≥ 65535 units) is an error, not silently clipped.
    """
    import open3d as o3d

    if not (depth_scale > 0 and math.isfinite(depth_scale)):
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    out = Path(out_dir)
    (out / "color").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = [
        f"# depth images (uint16, {depth_scale:g} units per metre, 0 = no depth)",
        "# timestamp filename",
    ]
    assoc_lines: list[str] = []
    gt_ts: list[float] = []
    gt_T: list[np.ndarray] = []
    intrinsics: Intrinsics | None = None
    max_raw = (_INVALID_RAW - 1) / depth_scale
    for n, f in enumerate(frames):
        if intrinsics is None:
            intrinsics = f.intrinsics
        elif f.intrinsics != intrinsics:
            raise ValueError(
                f"frame {f.index}: intrinsics differ from the first frame's ({f.intrinsics} vs {intrinsics})"
            )
        depth = np.nan_to_num(f.depth_m.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        if depth.max(initial=0.0) > max_raw:
            raise ValueError(
                f"frame {f.index}: depth {depth.max():.3f} m exceeds what uint16 holds "
                f"at depth_scale {depth_scale:g} "
                f"({max_raw:.3f} m)"
            )
        raw = np.round(np.clip(depth, 0.0, None) * depth_scale).astype(np.uint16)
        name = f"{n:06d}.png"
        color_rel, depth_rel = f"color/{name}", f"depth/{name}"
        if not cv2.imwrite(str(out / color_rel), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR)):
            raise SourceError("cannot write image", out / color_rel)
        if not cv2.imwrite(str(out / depth_rel), raw):
            raise SourceError("cannot write image", out / depth_rel)
        ts = f"{f.timestamp_s:.6f}"
        rgb_lines.append(f"{ts} {color_rel}")
        depth_lines.append(f"{ts} {depth_rel}")
        assoc_lines.append(f"{ts} {color_rel} {ts} {depth_rel}")
        if f.T_world_cam_gt is not None:
            gt_ts.append(f.timestamp_s)
            gt_T.append(f.T_world_cam_gt)
    if intrinsics is None:
        raise ValueError("no frames to write")
    (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (out / "associations.txt").write_text("\n".join(assoc_lines) + "\n")
    if gt_T:
        write_tum_trajectory(out / "groundtruth.txt", np.array(gt_ts), np.stack(gt_T))
    K = intrinsics
    (out / "intrinsics.json").write_text(
        json.dumps({**K.to_dict(), "depth_scale": float(depth_scale), "fps_hz": float(fps_hz)}, indent=1)
        + "\n"
    )
    (out / "intrinsics.txt").write_text(
        "# fx fy cx cy width height depth_scale(raw units per metre)\n"
        f"{K.fx!r} {K.fy!r} {K.cx!r} {K.cy!r} {K.width} {K.height} {depth_scale:g}\n"
    )
    for mesh, name in ((gt_mesh, "gt_mesh.ply"), (gt_mesh_full, "gt_mesh_full.ply")):
        if mesh is not None and not o3d.io.write_triangle_mesh(str(out / name), mesh, write_ascii=False):
            raise SourceError("cannot write mesh", out / name)
    return out
