"""Camera tracking for the edge: frame-to-frame RGB-D odometry with a quality signal.

The tracker wraps Open3D's tensor multi-scale RGB-D odometry (image pyramids, coarse to fine),
seeded by a constant-velocity prediction. Each frame gets a quality verdict from the inlier
fraction (``fitness``) and the size of the estimated motion; a frame that fails is re-tried
against the last keyframe from the predicted pose, and if that fails too the frame is marked
lost: its pose is the prediction and the pipeline does not fuse it, so a bad frame never
corrupts the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field

_o3c = o3d.core
_CPU = _o3c.Device("CPU:0")
# A frame starts (or restarts) a track only with this much of its depth in range: a frame with
# none taken as the reference left every later frame lost.
MIN_REFERENCE_DEPTH_FRACTION = 0.01
_METHODS = {
    "hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
    "point_to_plane": o3d.t.pipelines.odometry.Method.PointToPlane,
    "intensity": o3d.t.pipelines.odometry.Method.Intensity,
}


class TrackingParams(BaseModel):
    """Odometry settings (the ``edge.tracking`` config section)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # a misspelt option is an error

    method: Literal["hybrid", "point_to_plane", "intensity"] = Field(
        "hybrid", description="Open3D RGB-D odometry method: hybrid, point_to_plane or intensity"
    )
    # Iterations per pyramid level, coarsest level first (Open3D's convention). The finest
    # level costs most (~2.5 ms an iteration at 320x240 here, against ~0.3 at 80x60) but it is
    # what the ATE needs: on 7-Scenes, 300 frames, [10, 5, 1] 3.5 cm, [10, 5, 2] 2.8 cm,
    # [10, 5, 3] 2.3-2.6 cm (runs differ: Open3D's threaded sums), [10, 5, 4] 2.25 cm; a
    # fourth, coarser level is worse (5.4 cm). [10, 5, 4] keeps the ATE below Open3D's
    # dense SLAM loop (2.46 cm) with a margin, for ~3 ms a frame.
    iterations_per_level: list[int] = Field(
        default_factory=lambda: [10, 5, 4],
        min_length=1,
        description="odometry iterations per image pyramid level, coarsest level first",
    )
    depth_max_m: float = Field(
        4.0, gt=0, description="depth beyond this many metres is ignored by odometry and keyframe features"
    )
    depth_diff_m: float = Field(
        0.07,
        gt=0,
        description="odometry pairs whose depths differ by more than this many metres are outliers",
    )
    min_fitness: float = Field(
        0.25,
        ge=0,
        le=1,
        description="lowest odometry inlier fraction (fitness) for a frame's pose to be trusted",
    )
    max_translation_m: float = Field(
        0.30,
        gt=0,
        description="largest plausible camera move, in metres, from the reference frame "
        "(more: tracking failed)",
    )
    max_rotation_deg: float = Field(
        30.0,
        gt=0,
        description="largest plausible camera turn, in degrees, from the reference frame "
        "(more: tracking failed)",
    )
    keyframe_translation_m: float = Field(
        0.10, gt=0, description="a frame this many metres from the last keyframe becomes a keyframe"
    )
    keyframe_rotation_deg: float = Field(
        10.0, gt=0, description="a frame turned this many degrees from the last keyframe becomes a keyframe"
    )
    # Re-seed from ORB matches when the fitness falls below this fraction of the recent one.
    reseed_fitness_ratio: float = Field(
        0.85,
        gt=0,
        le=1,
        description="re-seed odometry from ORB matches when its fitness falls below "
        "this fraction of the recent fitness",
    )
    orb_features: int = Field(
        1000, ge=50, description="ORB keypoints per frame for re-seeding and relocalising the tracker"
    )
    # Coarse to fine by resolution too: frames wider than this are halved (repeatedly) before
    # tracking, so a 640x480 camera is tracked at 320x240 (4x fewer pixels, ~4x less time here;
    # ATE on 7-Scenes 2.4 vs 2.2 cm over 300 frames). 0 tracks at the input resolution.
    track_width_px: int = Field(
        320, ge=0, description="track at this width in pixels (input halved while wider; 0: input resolution)"
    )
    # What a frame is aligned to: the previous frame, or the last keyframe (falling back to the
    # previous frame). Measured on 7-Scenes at 320x240, 300 frames: previous 2.4 cm ATE,
    # keyframe 4.2 cm (the keyframe is up to 10 cm / 10 degrees away), so previous by default.
    reference: Literal["keyframe", "previous"] = Field(
        "previous",
        description="what a frame is aligned to: the previous frame, "
        "or the last keyframe (falling back to the previous)",
    )


@dataclass
class TrackResult:
    T_world_cam: np.ndarray
    ok: bool
    fitness: float
    inlier_rmse_m: float
    recovered: bool = False
    keyframe: bool = False


def rotation_angle_deg(T: np.ndarray) -> float:
    """Angle of the rotation part of a rigid transform, in degrees."""
    c = (np.trace(T[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def to_rgbd_image(color: np.ndarray, depth_m: np.ndarray) -> o3d.t.geometry.RGBDImage:
    """Open3D tensor RGBD image: colour as float32 in [0, 1], depth in metres (scale 1)."""
    c = _o3c.Tensor(np.ascontiguousarray(color, dtype=np.float32) / 255.0, device=_CPU)
    d = _o3c.Tensor(np.ascontiguousarray(depth_m, dtype=np.float32), device=_CPU)
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(c), o3d.t.geometry.Image(d))


def downscale_factor(width_px: int, target_width_px: int) -> int:
    """The largest power of two ``s`` (at most 8) with ``width_px / s >= target_width_px``; 1 if none."""
    s = 1
    if target_width_px <= 0:
        return 1
    while s < 8 and width_px // (2 * s) >= target_width_px:
        s *= 2
    return s


def scale_intrinsics(K: np.ndarray, s: int) -> np.ndarray:
    """Intrinsics of an image shrunk by ``s`` (pixel centres kept: ``c' = (c + 0.5) / s - 0.5``)."""
    Ks = np.asarray(K, np.float64).copy()
    if s == 1:
        return Ks
    Ks[0, 0] /= s
    Ks[1, 1] /= s
    Ks[0, 2] = (Ks[0, 2] + 0.5) / s - 0.5
    Ks[1, 2] = (Ks[1, 2] + 0.5) / s - 0.5
    return Ks


def downscale_rgbd(color: np.ndarray, depth_m: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Colour area-averaged, depth subsampled at block centres by ``s``.

    Why not average depth: across an object boundary the mean is a point on neither surface
    (a flying pixel); a sample is always a real measurement.
    """
    if s == 1:
        return color, depth_m
    h, w = depth_m.shape[0] // s, depth_m.shape[1] // s
    c = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
    d = np.ascontiguousarray(depth_m[s // 2 :: s, s // 2 :: s][:h, :w])
    return c, d


def _root(T: np.ndarray, n: int) -> np.ndarray:
    """A rigid step S with S^n ≈ T (translation and rotation angle divided by n), for velocity."""
    if n == 1:
        return T

    rvec, _ = cv2.Rodrigues(T[:3, :3])
    R, _ = cv2.Rodrigues(rvec / n)
    S = np.eye(4)
    S[:3, :3] = R
    S[:3, 3] = T[:3, 3] / n
    return S


@dataclass
class _Keyframe:
    rgbd: o3d.t.geometry.RGBDImage
    T_world_cam: np.ndarray
    color: np.ndarray
    depth_m: np.ndarray
    _orb: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (uv, xyz or NaN, desc)

    def orb(self, detector: cv2.ORB, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keypoints (pixels), their 3-D points in the camera (NaN without depth), descriptors."""
        if self._orb is None:
            grey = cv2.cvtColor(self.color, cv2.COLOR_RGB2GRAY)
            kps, desc = detector.detectAndCompute(grey, None)
            if desc is None or not kps:
                self._orb = (np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 32), np.uint8))
            else:
                uv = np.array([k.pt for k in kps], np.float64)
                u = np.clip(np.round(uv[:, 0]).astype(int), 0, self.depth_m.shape[1] - 1)
                v = np.clip(np.round(uv[:, 1]).astype(int), 0, self.depth_m.shape[0] - 1)
                z = self.depth_m[v, u].astype(np.float64)
                z[z <= 0] = np.nan
                xyz = np.stack([(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z], 1)
                self._orb = (uv, xyz, desc)
        return self._orb


def orb_seed(
    ref: _Keyframe, cur: _Keyframe, detector: cv2.ORB, K: np.ndarray, min_inliers: int = 15
) -> np.ndarray | None:
    """``T_ref_cur`` from ORB matches: 3-D points of ``ref`` against pixels of ``cur`` (PnP RANSAC)."""
    _, xyz_r, d_r = ref.orb(detector, K)
    uv_c, _, d_c = cur.orb(detector, K)
    if len(d_r) < min_inliers or len(d_c) < min_inliers:
        return None
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d_r, d_c)
    if len(matches) < min_inliers:
        return None
    ir = np.array([m.queryIdx for m in matches])
    ic = np.array([m.trainIdx for m in matches])
    ok = np.isfinite(xyz_r[ir, 2])
    if ok.sum() < min_inliers:
        return None
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        xyz_r[ir[ok]].astype(np.float64),
        uv_c[ic[ok]].astype(np.float64),
        K.astype(np.float64),
        None,
        reprojectionError=3.0,
        iterationsCount=200,
        flags=cv2.SOLVEPNP_EPNP,
    )
    if not found or inliers is None or len(inliers) < min_inliers:
        return None
    R, _ = cv2.Rodrigues(rvec)
    T_cur_ref = np.eye(4)
    T_cur_ref[:3, :3] = R
    T_cur_ref[:3, 3] = tvec.ravel()
    return np.linalg.inv(T_cur_ref)


@dataclass
class FrameToFrameTracker:
    """Tracks one camera; ``T_world_cam`` of the first frame is the identity (its own frame)."""

    K: np.ndarray
    params: TrackingParams = field(default_factory=TrackingParams)

    def __post_init__(self) -> None:
        self._K_full = np.asarray(self.K, dtype=np.float64)
        self._scale: int | None = None  # fixed by the first frame's width
        self._K_track = self._K_full
        self._K = _o3c.Tensor(self._K_full, device=_CPU)
        self._criteria = [
            o3d.t.pipelines.odometry.OdometryConvergenceCriteria(int(n))
            for n in self.params.iterations_per_level
        ]
        self._method = _METHODS[self.params.method]
        self._prev: _Keyframe | None = None
        self._keyframe: _Keyframe | None = None
        self._T_start = np.eye(4)  # the first frame's pose (see start_at)
        self._velocity = np.eye(4)  # T_prev_cur of one camera frame, from the last good step
        self._lost_streak = 0
        self._prev_index: int | None = None  # the source frame index of the reference, if known
        self.frames = 0
        self.lost = 0
        self.recovered = 0
        self.seeded = 0
        self._force_seed = False
        self._fitness_ref: float | None = None
        # Small patches and a low FAST threshold: enough keypoints on 160x120 frames too.
        self._orb = cv2.ORB_create(
            nfeatures=self.params.orb_features, nlevels=4, edgeThreshold=15, patchSize=15, fastThreshold=7
        )

    @property
    def scale(self) -> int:
        """The factor frames are shrunk by before tracking (1 until the first frame)."""
        return self._scale or 1

    def _prepare(self, color: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._scale is None:
            self._scale = downscale_factor(int(depth_m.shape[1]), self.params.track_width_px)
            self._K_track = scale_intrinsics(self._K_full, self._scale)
            self._K = _o3c.Tensor(self._K_track, device=_CPU)
        return downscale_rgbd(color, depth_m, self._scale)

    def reset(
        self, color: np.ndarray, depth_m: np.ndarray, T_world_cam: np.ndarray, index: int | None = None
    ) -> None:
        """Continue a track from this frame (source index ``index``, if known) at this pose
        (after another node tracked meanwhile). A frame with no usable depth cannot be the
        reference: the next frame with depth starts the track at this pose (the motion between
        the two is not tracked)."""
        color, depth_m = self._prepare(color, depth_m)
        if self._usable_depth(depth_m):
            ref = _Keyframe(
                to_rgbd_image(color, depth_m), np.asarray(T_world_cam, np.float64), color, depth_m
            )
            self._prev = self._keyframe = ref
        else:  # no reference to track against: the next frame with depth starts here
            self._prev = self._keyframe = None
            self._T_start = np.asarray(T_world_cam, np.float64).copy()
        self._velocity = np.eye(4)
        self._lost_streak = 0
        self._prev_index = index
        self._fitness_ref = None
        self.frames = max(self.frames, 1)
        self._force_seed = True  # no velocity to predict from: seed the next step from features

    def start_at(self, T_world_cam: np.ndarray) -> None:
        """Pose the first frame at ``T_world_cam`` instead of the identity (a stream that goes on
        after a break with no frame to track from: a camera's edge restarted)."""
        if self._prev is not None:
            raise RuntimeError("start_at is for a track that has no frame yet; use reset")
        T = np.asarray(T_world_cam, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_cam must be a finite 4x4 matrix, got shape {T.shape}")
        self._T_start = T.copy()

    def _odometry(
        self, src: o3d.t.geometry.RGBDImage, dst: o3d.t.geometry.RGBDImage, T_dst_src0: np.ndarray
    ) -> tuple[np.ndarray, float, float]:
        try:
            res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                src,
                dst,
                self._K,
                _o3c.Tensor(T_dst_src0, _o3c.float64),
                1.0,
                self.params.depth_max_m,
                self._criteria,
                self._method,
                o3d.t.pipelines.odometry.OdometryLossParams(depth_outlier_trunc=self.params.depth_diff_m),
            )
        except RuntimeError:
            # Open3D raises on a singular system (no depth, no texture: a covered lens): that is
            # a frame that cannot be tracked, not an error of the edge.
            return np.asarray(T_dst_src0, np.float64), 0.0, float("inf")
        return res.transformation.numpy().astype(np.float64), float(res.fitness), float(res.inlier_rmse)

    def _plausible(self, T_step: np.ndarray, fitness: float) -> bool:
        return bool(
            np.all(np.isfinite(T_step))
            and fitness >= self.params.min_fitness
            and np.linalg.norm(T_step[:3, 3]) <= self.params.max_translation_m
            and rotation_angle_deg(T_step) <= self.params.max_rotation_deg
        )

    def _best(
        self, cur: _Keyframe, ref: _Keyframe, T_guess: np.ndarray, force_seed: bool
    ) -> tuple[np.ndarray, float, float, bool]:
        """Odometry from the guess; re-seeded from ORB matches when the result looks poor."""
        T_step, fitness, rmse = self._odometry(cur.rgbd, ref.rgbd, T_guess)
        seeded = False
        poor = not self._plausible(T_step, fitness) or (
            self._fitness_ref is not None and fitness < self.params.reseed_fitness_ratio * self._fitness_ref
        )
        if force_seed or poor:
            seed = orb_seed(ref, cur, self._orb, self._K_track)
            if seed is not None:
                T2, f2, r2 = self._odometry(cur.rgbd, ref.rgbd, seed)
                # Without a motion prior, the guess can converge to a wrong minimum with a high
                # inlier fraction on self-similar scenes: trust the feature seed unless it is
                # clearly worse (seen: identity guess 0.28 m off at fitness 0.95, the seed right
                # at 0.84, after a resume on a fast synthetic camera).
                margin = 0.8 if force_seed else 1.0
                if f2 > margin * fitness:
                    T_step, fitness, rmse, seeded = T2, f2, r2, True
        return T_step, fitness, rmse, seeded

    def _usable_depth(self, depth_m: np.ndarray) -> bool:
        """Whether a (tracking-size) depth image can be a reference: at least
        ``MIN_REFERENCE_DEPTH_FRACTION`` of its pixels within (0, depth_max_m]."""
        valid = np.count_nonzero((depth_m > 0) & (depth_m <= self.params.depth_max_m))
        return valid >= MIN_REFERENCE_DEPTH_FRACTION * depth_m.size

    def _steps(self, index: int | None) -> int:
        """Camera frames from the reference to this one: the constant-velocity model's steps.

        By source frame index when both are known, so that frames the edge dropped (it fell
        behind a real-time camera) count, like frames lost since the reference; else one per
        call. Counting calls made every prediction after an irregular gap wrong by the frames
        skipped: the synthetic room, 240 frames, every 1 to 20th kept, ATE 8 to 15 cm (every 8th
        kept: 0.2 cm).
        """
        if index is not None and self._prev_index is not None and index > self._prev_index:
            return int(index - self._prev_index)
        return self._lost_streak + 1

    def track(self, color: np.ndarray, depth_m: np.ndarray, index: int | None = None) -> TrackResult:
        """Estimate ``T_world_cam`` for the next frame (full-resolution images in, see ``scale``;
        ``index``: its source frame index, which times the motion model across dropped frames)."""
        color, depth_m = self._prepare(color, depth_m)
        rgbd = to_rgbd_image(color, depth_m)
        self.frames += 1
        if self._prev is None:
            T = self._T_start.copy()
            if not self._usable_depth(depth_m):
                # Not a reference: every later frame would be lost against it (a sensor
                # warming up, a covered lens). The first frame with depth starts the track.
                self.lost += 1
                return TrackResult(T, False, 0.0, 0.0)
            self._prev = self._keyframe = _Keyframe(rgbd, T, color, depth_m)
            self._prev_index = index
            self._force_seed = True  # no velocity yet: the next step is seeded from features
            return TrackResult(T, True, 1.0, 0.0, keyframe=True)

        cur = _Keyframe(rgbd, np.eye(4), color, depth_m)
        steps = self._steps(index)
        T_guess = np.linalg.matrix_power(self._velocity, steps)
        T_pred = self._prev.T_world_cam @ T_guess
        # No velocity yet on the second frame: seed it from features.
        force = self.frames == 2 or self._force_seed
        self._force_seed = False
        # Frame-to-keyframe: while the keyframe still overlaps, errors add up per keyframe, not
        # per frame (a slow camera drifts far less); the previous frame is the fallback.
        ref = self._prev
        if self.params.reference == "keyframe" and self._keyframe is not None and not force:
            ref = self._keyframe
            T_guess = np.linalg.inv(ref.T_world_cam) @ T_pred
        T_step, fitness, rmse, seeded = self._best(cur, ref, T_guess, force_seed=force)
        if ref is not self._prev and not self._plausible(T_step, fitness):
            ref = self._prev
            T_guess = np.linalg.matrix_power(self._velocity, steps)
            T_step, fitness, rmse, seeded = self._best(cur, ref, T_guess, force_seed=False)
        self.seeded += int(seeded)
        recovered = False
        if self._plausible(T_step, fitness):
            T = ref.T_world_cam @ T_step
        else:
            # Relocalise against the last keyframe, from the predicted pose or from features.
            kf = self._keyframe
            T_kf_guess = np.linalg.inv(kf.T_world_cam) @ T_pred
            T_kf_cur, fitness, rmse, _ = self._best(cur, kf, T_kf_guess, force_seed=True)
            T_corr = np.linalg.inv(T_kf_guess) @ T_kf_cur
            ok = self._plausible(T_kf_cur, fitness) or (
                fitness >= self.params.min_fitness
                and np.linalg.norm(T_corr[:3, 3]) <= self.params.max_translation_m * steps
            )
            if ok:
                T = kf.T_world_cam @ T_kf_cur
                recovered = True
                self.recovered += 1
            else:
                self.lost += 1
                # Keep the prediction, but this frame never becomes the reference.
                self._lost_streak += 1
                return TrackResult(T_pred, False, fitness, rmse)

        self._fitness_ref = fitness if self._fitness_ref is None else 0.8 * self._fitness_ref + 0.2 * fitness
        cur.T_world_cam = T
        T_prev_cur = np.linalg.inv(self._prev.T_world_cam) @ T
        self._velocity = _root(T_prev_cur, steps)
        self._lost_streak = 0
        self._prev = cur
        self._prev_index = index
        T_kf = np.linalg.inv(self._keyframe.T_world_cam) @ T
        is_kf = (
            np.linalg.norm(T_kf[:3, 3]) >= self.params.keyframe_translation_m
            or rotation_angle_deg(T_kf) >= self.params.keyframe_rotation_deg
        )
        if is_kf:
            self._keyframe = cur
        return TrackResult(T, True, fitness, rmse, recovered=recovered, keyframe=is_kf)
