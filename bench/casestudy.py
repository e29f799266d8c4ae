"""The seed paper's case study, measured: an object on a calibrated turntable, N views of M×M pixels.

The seed reconstructs an object from N calibrated images at angles θ_i, fits a surface under a
smoothness prior λ∬‖∇²S‖² with a minimum spacing d_min, scores it by RMSE (its eq. 34), and
compares an "energy-efficient" edge method with a "traditional" one. This benchmark runs that
experiment with real code on the :class:`~edge_node.sources.turntable.TurntableSource`
("bunny-like", 0.25 m, camera circle 0.6 m, 20° elevation, 40° field of view, Gaussian depth
noise σ = 2 mm) and prints two tables:

**Methods** (per (N, M): N = 10 at 256 px; unless ``quick`` also N = 36 at 256 and at 512 px), all on
the same 4 mm TSDF grid (16 mm truncation), scored against the same ground truth:

1. ``edgerecon`` — the placement chosen by the scheduler's cost model
   (:func:`scheduler.policy.assign`, C = α·L + β·E per frame) from the figures measured below:
   ``local`` = the edge runs :class:`~edge_node.pipeline.EdgePipeline` (poses from the calibrated
   turntable: GT poses are legitimate here, the rig is calibrated; fusion; ORB keyframe
   features; fragments encoded as on the wire) and ships fragments plus its 16-bit PNG depth images
   (the refinement's observations); ``cloud`` = the edge ships every frame (JPEG + PNG) and the
   cloud fuses them. Either way the cloud fuses (:class:`~cloud_node.fusion.CloudFusion` /
   :class:`~edge_node.fusion.FragmentVolume`) and then refines the mesh with
   :func:`cloud_node.refine.refine_mesh` (λ = 3, chosen on a noisy sphere, not on this object;
   4 CG iterations; d_min = 0.8 mm) against the depth pixels lifted to 3-D.
2. ``edgerecon-local-norefine`` — ablation: the local fragment path without refinement.
3. ``cloud-streaming`` — the "traditional" method: every frame JPEG (q90) + PNG (mm) to the cloud,
   all fusion there, no refinement.
4. ``open3d-dense-slam`` — :mod:`bench.open3d_baseline`, Open3D's single-process frame-to-model
   loop (its own tracking; its first camera is placed at the GT first pose). Its tracking assumes
   video-rate motion, so large turntable steps can lose it: that is reported, not hidden.
5. ``open3d-vbg-gt-poses`` — a plain Open3D ``VoxelBlockGrid`` integration of all raw frames with
   GT poses in one process (what Open3D alone does with a calibrated rig).
6. ``poisson`` — Open3D screened Poisson (depth 8) of the fused point cloud: the streamed frames'
   depth back-projected with GT poses, merged, 1.5 mm voxel-downsampled, normals from 20 neighbours
   oriented to each view's camera; vertices below the 5 % density quantile trimmed.

Figures: ``rmse_m`` = the seed's eq. 34, sqrt(mean d²) from 50 000 area-uniform samples of the
result to the *exact* GT surface (point-to-triangle, :func:`cloud_node.refine.surface_rmse_m`);
``fscore`` at **5 mm** (2 % of the object's size, about a voxel; ``fscore_2mm`` beside it, because
5 mm saturates near 0.99 here) from :func:`evaluation.mesh_metrics` against the *visible* GT
surface (the underside is never seen); ``seconds`` = measured wall time of that method's
processing on this host (stages run one after another; rendering and scoring excluded);
``energy_j`` = **modelled**: Σ over devices of profile busy power × (measured seconds /
profile relative_speed) + radio/NIC joules per byte on both ends, with the edge on
``jetson-orin-nano`` and the cloud on ``cloud-gpu-server`` (``scheduler/profiles``); no RAPL is
read; ``bytes`` = what crosses the edge→cloud link (0 for single-process methods).

**Refinement** (the seed's Table 3, real numbers): on the noisy N = 10, 256 px case, RMSE per
iteration of :func:`~cloud_node.refine.refine_mesh` from edgerecon's fused mesh for several λ
(CG, and GD at λ = 3 for the solver comparison). Small λ lowers the RMSE; λ ≥ 100 over-smooths.
"""

from __future__ import annotations

import os

# OpenBLAS threads fight Open3D's kernels for the two cores (design notes).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from rich.console import Console
from rich.table import Table

import bench.common as common
from cloud_node.fusion import CloudFusion, CloudParams
from cloud_node.refine import RefineParams, RefineResult, refine_mesh, surface_rmse_m
from edge_node.fusion import FragmentVolume, FusionParams
from edge_node.odometry import TrackingParams, TrackResult, rotation_angle_deg
from edge_node.pipeline import EdgeParams, EdgePipeline
from edge_node.sources.base import Intrinsics, RGBDFrame
from edge_node.sources.turntable import TurntableConfig, TurntableSource
from evaluation import mesh_metrics
from proto import Fragment, decode, encode

__all__ = [
    "FSCORE_THRESHOLD_M",
    "FULL_CASES",
    "QUICK_CASES",
    "CaseConfig",
    "CaseStudyError",
    "run_casestudy",
]

FSCORE_THRESHOLD_M = 0.005
FSCORE_FINE_M = 0.002
VOXEL_M = 0.004
SDF_TRUNC_M = 0.016
DEPTH_MAX_M = 1.5
DEPTH_SCALE = 1000.0  # PNG depth in millimetres
JPEG_QUALITY = 90
EDGE_PROFILE = "jetson-orin-nano"
CLOUD_PROFILE = "cloud-gpu-server"
EDGE_LINK_BPS = 50e6  # a Wi-Fi uplink
CLOUD_LINK_BPS = 1e9
RTT_S = 0.03
REFINE_LAMBDA = 3.0
REFINE_ITERATIONS = 4
REFINE_D_MIN_M = 0.2 * VOXEL_M
REFINE_PARAMS = RefineParams(k_neighbours=8)
TABLE3_LAMBDAS = (0.0, 0.3, 1.0, 3.0, 10.0, 100.0, 1e4)
TABLE3_ITERATIONS = 10
RMSE_SAMPLES = 50_000
SCORE_SAMPLES = 100_000
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class CaseStudyError(common.BenchError):
    """Bad case-study settings (a SourceError, so the CLI reports it as bad input)."""


@dataclass(frozen=True)
class CaseConfig:
    """One (N, M) configuration of the turntable."""

    views: int
    size_px: int
    object: str = "bunny-like"
    depth_noise_m: float = 0.002
    seed: int = 0

    def turntable(self) -> TurntableConfig:
        return TurntableConfig(
            views=self.views,
            size_px=self.size_px,
            object=self.object,
            depth_noise_m=self.depth_noise_m,
            seed=self.seed,
        )


QUICK_CASES = (CaseConfig(10, 256),)
FULL_CASES = (CaseConfig(10, 256), CaseConfig(36, 256), CaseConfig(36, 512))


# ----------------------------------------------------------------------------- the stages


class _CalibratedTracker:
    """Stands in for the edge's odometry on a calibrated rig: returns the rig's pose of each view.

    ``EdgePipeline`` asks its tracker for ``T_world_cam``; here that is the turntable's calibrated
    pose, handed over before each frame. Keyframes follow the tracker's own rule (10 cm or 10°
    from the last keyframe), so ORB features are extracted as they would be.
    """

    def __init__(self, params: TrackingParams) -> None:
        self.params = params
        self.next_T_world_cam: np.ndarray | None = None
        self._kf: np.ndarray | None = None

    def reset(
        self, color: np.ndarray, depth_m: np.ndarray, T_world_cam: np.ndarray, index: int | None = None
    ) -> None:
        """Restart from a known pose (the pipeline's ``resume``): it becomes the last keyframe."""
        self._kf = np.asarray(T_world_cam, np.float64).copy()

    def track(self, color: np.ndarray, depth_m: np.ndarray, index: int | None = None) -> TrackResult:
        """The pose handed over for this frame (``index``, the source frame's, is not needed)."""
        T = self.next_T_world_cam
        if T is None:
            raise CaseStudyError("calibrated tracker: no pose was handed over for this frame")
        is_kf = self._kf is None
        if not is_kf:
            T_kf = np.linalg.inv(self._kf) @ T
            is_kf = (
                np.linalg.norm(T_kf[:3, 3]) >= self.params.keyframe_translation_m
                or rotation_angle_deg(T_kf) >= self.params.keyframe_rotation_deg
            )
        if is_kf:
            self._kf = T.copy()
        self.next_T_world_cam = None
        return TrackResult(T.copy(), True, 1.0, 0.0, keyframe=is_kf)


def _fusion_params() -> FusionParams:
    return FusionParams(voxel_size_m=VOXEL_M, sdf_trunc_m=SDF_TRUNC_M, depth_max_m=DEPTH_MAX_M)


def _edge_params() -> EdgeParams:
    return EdgeParams(fusion=_fusion_params(), tracking=TrackingParams(depth_max_m=DEPTH_MAX_M))


@dataclass
class _Stage:
    """A stage's output and where (edge or cloud) its measured seconds were spent."""

    edge_s: float = 0.0
    cloud_s: float = 0.0
    bytes: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def _edge_fragments(frames: Sequence[RGBDFrame], K: Intrinsics) -> tuple[list[bytes], _Stage]:
    """EdgePipeline with calibrated poses; fragments encoded exactly as the edge would put them."""
    params = _edge_params()
    pipe = EdgePipeline("turntable-edge", K, params)
    tracker = _CalibratedTracker(params.tracking)
    pipe.tracker = tracker  # the calibrated rig replaces odometry (see _CalibratedTracker)
    payloads: list[bytes] = []
    t0 = time.perf_counter()
    for f in frames:
        tracker.next_T_world_cam = f.T_world_cam_gt
        payloads.extend(encode(frag) for frag in pipe.process(f))
    last = pipe.finish()
    if last is not None:
        payloads.append(encode(last))
    edge_s = time.perf_counter() - t0
    st = _Stage(edge_s=edge_s, bytes=sum(len(p) for p in payloads))
    st.extra = {"fragments": len(payloads), "keyframes": pipe.stats.keyframes}
    return payloads, st


def _cloud_fuse_fragments(payloads: Sequence[bytes]) -> tuple[o3d.geometry.TriangleMesh, _Stage]:
    t0 = time.perf_counter()
    cloud = CloudFusion(CloudParams(mesh_weight_threshold=1.0))
    for p in payloads:
        cloud.add_fragment(decode(p, Fragment))
    mesh = cloud.mesh()
    return mesh, _Stage(cloud_s=time.perf_counter() - t0)


def _encode_frames(frames: Sequence[RGBDFrame]) -> tuple[list[tuple[bytes, bytes]], _Stage]:
    """JPEG colour + 16-bit PNG depth (mm) per frame: the cheap usual way of streaming RGB-D."""
    out: list[tuple[bytes, bytes]] = []
    t0 = time.perf_counter()
    for f in frames:
        ok1, jpg = cv2.imencode(
            ".jpg", cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        )
        raw = np.clip(f.depth_m * DEPTH_SCALE, 0, 65535).round().astype(np.uint16)
        ok2, png = cv2.imencode(".png", raw)
        if not (ok1 and ok2):
            raise CaseStudyError(f"frame {f.index}: OpenCV could not encode JPEG/PNG")
        out.append((jpg.tobytes(), png.tobytes()))
    st = _Stage(edge_s=time.perf_counter() - t0, bytes=sum(len(a) + len(b) for a, b in out))
    st.extra = {"depth_png_bytes": sum(len(b) for _, b in out)}
    return out, st


def _decode_depth(png: bytes) -> np.ndarray:
    raw = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    return (raw.astype(np.float32) / np.float32(DEPTH_SCALE)).astype(np.float32)


def _cloud_fuse_frames(
    encoded: Sequence[tuple[bytes, bytes]], K: Intrinsics, poses: np.ndarray
) -> tuple[o3d.geometry.TriangleMesh, list[np.ndarray], _Stage]:
    """Decode the streamed frames and fuse them all on the cloud (GT poses: calibrated rig)."""
    t0 = time.perf_counter()
    vol = FragmentVolume(_fusion_params())
    Km = K.matrix()
    depths = []
    depth_decode_s = 0.0
    for (jpg, png), T in zip(encoded, poses, strict=True):
        color = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        td = time.perf_counter()
        depth = _decode_depth(png)
        depth_decode_s += time.perf_counter() - td
        depths.append(depth)
        vol.integrate(depth, color, Km, T)
    mesh = vol.mesh(1.0)
    return mesh, depths, _Stage(cloud_s=time.perf_counter() - t0, extra={"depth_decode_s": depth_decode_s})


def _backproject(depths: Sequence[np.ndarray], K: Intrinsics, poses: np.ndarray) -> np.ndarray:
    """World points of every depth pixel (the seed's pixels lifted with K·R(θ_i))."""
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    out = []
    for d, T in zip(depths, poses, strict=True):
        ok = d > 0
        p = rays[ok] * d[ok, None].astype(np.float64)
        out.append(p @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(out) if out else np.zeros((0, 3))


def _refine(
    mesh: o3d.geometry.TriangleMesh, depths: Sequence[np.ndarray], K: Intrinsics, poses: np.ndarray, gt: Any
) -> tuple[RefineResult, _Stage]:
    t0 = time.perf_counter()
    pts = _backproject(depths, K, poses)
    lift_s = time.perf_counter() - t0
    res = refine_mesh(
        mesh, pts, REFINE_LAMBDA, REFINE_D_MIN_M, REFINE_ITERATIONS, "cg", gt=gt, params=REFINE_PARAMS
    )
    st = _Stage(cloud_s=lift_s + res.seconds)
    st.extra = {"refine_s": res.seconds, "refine_points": len(pts)}
    return res, st


def _open3d_slam(frames: Sequence[RGBDFrame], K: Intrinsics) -> tuple[o3d.geometry.TriangleMesh, _Stage]:
    from bench.open3d_baseline import Open3DSlamParams, run_open3d_slam

    params = Open3DSlamParams(
        voxel_size_m=VOXEL_M,
        sdf_trunc_m=SDF_TRUNC_M,
        depth_max_m=DEPTH_MAX_M,
        mesh_weight_threshold=1.0,
    )
    res = run_open3d_slam(frames, K, params)
    mesh = res.mesh
    # Its world is its first camera: put that camera at the rig's first pose.
    T0 = frames[0].T_world_cam_gt
    if len(mesh.vertices):
        mesh.transform(T0)
    est = np.einsum("ij,njk->nik", T0, res.T_world_cam)[:, :3, 3]
    gt = np.stack([f.T_world_cam_gt for f in frames])[:, :3, 3]
    st = _Stage(edge_s=float(res.frame_ms.sum()) / 1e3 + res.mesh_s)
    st.extra = {
        "lost_frames": res.lost_frames,
        "frames_integrated": res.frames_integrated,
        "camera_position_rmse_m": float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1)))),
        "lost_reasons": {str(k): _ANSI.sub("", v) for k, v in list(res.lost_reasons.items())[:5]},
    }
    return mesh, st


def _open3d_vbg(frames: Sequence[RGBDFrame], K: Intrinsics) -> tuple[o3d.geometry.TriangleMesh, _Stage]:
    """Plain Open3D: one VoxelBlockGrid, every raw frame integrated at its GT pose, one process."""
    dev = o3d.core.Device("CPU:0")
    t0 = time.perf_counter()
    vbg = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color"),
        (o3d.core.float32, o3d.core.float32, o3d.core.float32),
        ((1), (1), (3)),
        VOXEL_M,
        16,
        1024,  # initial blocks: Open3D zero-fills them up front, and its CPU hash map grows
        dev,
    )
    Kt = o3d.core.Tensor(K.matrix(), o3d.core.float64)
    mult = SDF_TRUNC_M / VOXEL_M
    for f in frames:
        depth = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(f.depth_m), device=dev))
        color = o3d.t.geometry.Image(
            o3d.core.Tensor(np.ascontiguousarray(f.color, dtype=np.float32) / 255.0, device=dev)
        )
        extrinsic = o3d.core.Tensor(np.linalg.inv(f.T_world_cam_gt), o3d.core.float64)
        bc = vbg.compute_unique_block_coordinates(depth, Kt, extrinsic, 1.0, DEPTH_MAX_M, mult)
        vbg.integrate(bc, depth, color, Kt, extrinsic, 1.0, DEPTH_MAX_M, mult)
    # Open3D keeps voxels with weight > threshold: just below 1 keeps everything seen once, as above.
    mesh = vbg.extract_triangle_mesh(1.0 - 1e-6).to_legacy()
    mesh.compute_vertex_normals()
    return mesh, _Stage(edge_s=time.perf_counter() - t0)


def _poisson(
    depths: Sequence[np.ndarray], K: Intrinsics, poses: np.ndarray
) -> tuple[o3d.geometry.TriangleMesh, _Stage]:
    """Screened Poisson of the fused point cloud of the streamed frames (runs on the cloud)."""
    t0 = time.perf_counter()
    merged = o3d.geometry.PointCloud()
    for d, T in zip(depths, poses, strict=True):
        pts = _backproject([d], K, T[None])
        if len(pts) < 30:
            continue
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        pc.orient_normals_towards_camera_location(T[:3, 3])
        merged += pc
    merged = merged.voxel_down_sample(0.0015)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(merged, depth=8)
    density = np.asarray(density)
    if len(density):
        mesh.remove_vertices_by_mask(density < np.quantile(density, 0.05))
    bbox = merged.get_axis_aligned_bounding_box()
    mesh = mesh.crop(bbox)
    mesh.compute_vertex_normals()
    st = _Stage(cloud_s=time.perf_counter() - t0)
    st.extra = {"poisson_points": len(merged.points)}
    return mesh, st


# ----------------------------------------------------------------------------- scoring, energy


def _score(mesh: o3d.geometry.TriangleMesh, gt: o3d.geometry.TriangleMesh, visible: Any) -> dict[str, Any]:
    if len(mesh.triangles) == 0:
        return {
            "rmse_m": None,
            "fscore": 0.0,
            "fscore_2mm": 0.0,
            "precision": 0.0,
            "recall": 0.0,
            "triangles": 0,
        }
    m5 = mesh_metrics(mesh, visible, threshold_m=FSCORE_THRESHOLD_M, n_samples=SCORE_SAMPLES)
    m2 = mesh_metrics(mesh, visible, threshold_m=FSCORE_FINE_M, n_samples=SCORE_SAMPLES)
    return {
        "rmse_m": surface_rmse_m(mesh, gt, RMSE_SAMPLES),
        "fscore": m5.fscore,
        "fscore_2mm": m2.fscore,
        "precision": m5.precision,
        "recall": m5.recall,
        "chamfer_m": common.finite_or_none(m5.chamfer_m),
        "triangles": len(mesh.triangles),
    }


@dataclass(frozen=True)
class _EnergyModel:
    edge: Any
    cloud: Any

    def joules(self, edge_s: float, cloud_s: float, nbytes: int) -> float:
        e = self.edge.p_active_w * edge_s / self.edge.relative_speed
        e += self.cloud.p_active_w * cloud_s / self.cloud.relative_speed
        e += (self.edge.radio_j_per_byte + self.cloud.radio_j_per_byte) * nbytes
        return float(e)

    def describe(self) -> dict[str, Any]:
        return {
            "energy_source": "modelled",
            "formula": "p_active_w(edge) * edge_s / relative_speed(edge) + p_active_w(cloud) * cloud_s / "
            "relative_speed(cloud) + (radio_j_per_byte(edge) + radio_j_per_byte(cloud)) * bytes",
            "edge_profile": self.edge.name,
            "cloud_profile": self.cloud.name,
            "edge": {k: getattr(self.edge, k) for k in ("p_active_w", "relative_speed", "radio_j_per_byte")},
            "cloud": {
                k: getattr(self.cloud, k) for k in ("p_active_w", "relative_speed", "radio_j_per_byte")
            },
            "note": "seconds are measured on this host and scaled by each profile's relative_speed; "
            "busy power only (idle time not charged); no RAPL counters read",
        }


def _schedule(
    n: int,
    fps_hz: float,
    local_edge_s: float,
    local_bytes: int,
    stream_edge_s: float,
    stream_bytes: int,
    stream_cloud_s: float,
    energy: _EnergyModel,
) -> dict[str, Any]:
    """The scheduler's choice for this edge from the measured per-frame figures."""
    from scheduler.policy import EdgeObservation, TargetObservation, Weights, assign, options_for

    ep, cp = energy.edge, energy.cloud
    t_cloud = stream_cloud_s / n / cp.relative_speed
    edge = EdgeObservation(
        edge_id="turntable-edge",
        profile=ep,
        fps_target=fps_hz,
        t_exec_local_s=local_edge_s / n / ep.relative_speed,
        current_frequency_hz=ep.dvfs_levels[-1].frequency_hz,
        frame_bytes_offload=stream_bytes / n,
        fragment_bytes_per_frame=local_bytes / n,
        link_rate_bps=EDGE_LINK_BPS,
        rtt_s=RTT_S,
        battery_pct=None,
        unix_s=0.0,
        t_encode_s=stream_edge_s / n / ep.relative_speed,
    )
    cloud = TargetObservation(
        target_id="cloud",
        kind="cloud",
        profile=cp,
        capacity_fps=1.0 / max(t_cloud, 1e-6),
        load_fps=0.0,
        link_rate_bps=CLOUD_LINK_BPS,
        t_exec_s_per_frame=t_cloud,
        unix_s=0.0,
    )
    chosen = assign([edge], [cloud], Weights())["turntable-edge"]
    opts = options_for(edge, [cloud], Weights())
    return {
        "placement": chosen.placement,
        "reason": chosen.reason,
        "options": [
            {
                "placement": o.placement,
                "cost": o.cost,
                "latency_s": o.latency_s,
                "energy_j_per_frame": o.energy_j,
                "feasible": o.feasible,
                "reason": o.reason,
            }
            for o in opts
        ],
        "assumptions": {
            "edge_link_bps": EDGE_LINK_BPS,
            "cloud_link_bps": CLOUD_LINK_BPS,
            "rtt_s": RTT_S,
            "fps_target": fps_hz,
            "local_bytes_include": "fragments + 16-bit PNG depth of every view (the refinement's data)",
        },
    }


# ----------------------------------------------------------------------------- one case


def _run_case(
    case: CaseConfig, energy: _EnergyModel, console: Console, quiet: bool
) -> tuple[list[dict[str, Any]], dict[str, Any], tuple[Any, ...]]:
    src = TurntableSource(case.turntable())
    K = src.intrinsics
    frames = list(src)
    poses = np.stack([f.T_world_cam_gt for f in frames])
    gt = src.gt_mesh()
    visible = src.visible_mesh()
    n, m = case.views, case.size_px

    def say(text: str) -> None:
        if not quiet:
            console.print(f"  [{n} views @ {m}px] {text}", highlight=False)

    rows: list[dict[str, Any]] = []

    def add(method: str, mesh: o3d.geometry.TriangleMesh, st: _Stage, **extra: Any) -> None:
        seconds = st.edge_s + st.cloud_s
        rows.append(
            {
                "method": method,
                "views": n,
                "resolution": [m, m],
                **_score(mesh, gt, visible),
                "seconds": seconds,
                "edge_s": st.edge_s,
                "cloud_s": st.cloud_s,
                "energy_j": energy.joules(st.edge_s, st.cloud_s, st.bytes),
                "energy_source": "modelled",
                "bytes": int(st.bytes),
                **st.extra,
                **extra,
            }
        )

    say("edge pipeline (fragments)")
    payloads, frag_st = _edge_fragments(frames, K)
    frag_mesh, frag_cloud_st = _cloud_fuse_fragments(payloads)
    say("streaming frames (JPEG+PNG)")
    encoded, enc_st = _encode_frames(frames)
    stream_mesh, depths, stream_cloud_st = _cloud_fuse_frames(encoded, K, poses)
    depth_png_bytes = int(enc_st.extra["depth_png_bytes"])
    # Local placement with refinement also ships the depth PNGs; encoding them is about the PNG
    # share of the JPEG+PNG encode time (measured together), charged in full to stay conservative.
    local_bytes = frag_st.bytes + depth_png_bytes
    local_edge_s = frag_st.edge_s + enc_st.edge_s
    decision = _schedule(
        n,
        src.fps_hz,
        local_edge_s,
        local_bytes,
        enc_st.edge_s,
        enc_st.bytes,
        stream_cloud_st.cloud_s,
        energy,
    )
    say(f"scheduler placed the edge's work: {decision['placement']}; refining")
    if decision["placement"] == "local":
        base_mesh = frag_mesh
        st = _Stage(
            edge_s=local_edge_s,
            cloud_s=frag_cloud_st.cloud_s + stream_cloud_st.extra["depth_decode_s"],
            bytes=local_bytes,
            extra={"fragments": frag_st.extra["fragments"], "fragment_bytes": frag_st.bytes},
        )
    else:
        base_mesh = stream_mesh
        st = _Stage(edge_s=enc_st.edge_s, cloud_s=stream_cloud_st.cloud_s, bytes=enc_st.bytes)
    refined, ref_st = _refine(base_mesh, depths, K, poses, gt)
    st.cloud_s += ref_st.cloud_s
    st.extra.update(ref_st.extra)
    add(
        "edgerecon",
        refined.mesh,
        st,
        placement=decision["placement"],
        refine={"lambda": REFINE_LAMBDA, "iterations": REFINE_ITERATIONS, "d_min_m": REFINE_D_MIN_M},
    )
    add(
        "edgerecon-local-norefine",
        frag_mesh,
        _Stage(
            edge_s=frag_st.edge_s,
            cloud_s=frag_cloud_st.cloud_s,
            bytes=frag_st.bytes,
            extra=dict(frag_st.extra),
        ),
        placement="local",
    )
    add(
        "cloud-streaming",
        stream_mesh,
        _Stage(edge_s=enc_st.edge_s, cloud_s=stream_cloud_st.cloud_s, bytes=enc_st.bytes),
        placement="cloud",
    )
    say("Open3D dense SLAM")
    o3_mesh, o3_st = _open3d_slam(frames, K)
    add("open3d-dense-slam", o3_mesh, o3_st, placement="single process")
    say("Open3D VoxelBlockGrid with GT poses")
    vbg_mesh, vbg_st = _open3d_vbg(frames, K)
    add("open3d-vbg-gt-poses", vbg_mesh, vbg_st, placement="single process")
    say("Poisson")
    poi_mesh, poi_st = _poisson(depths, K, poses)
    poi_st.edge_s, poi_st.bytes = enc_st.edge_s, enc_st.bytes
    add("poisson", poi_mesh, poi_st, placement="cloud")
    case_info = {
        "views": n,
        "resolution": [m, m],
        "object": case.object,
        "depth_noise_m": case.depth_noise_m,
        "scheduler": decision,
        "gt_area_m2": gt.get_surface_area(),
        "visible_area_m2": visible.get_surface_area(),
    }
    return rows, case_info, (base_mesh, depths, K, poses, gt)


def _table3(
    mesh: o3d.geometry.TriangleMesh,
    depths: Sequence[np.ndarray],
    K: Intrinsics,
    poses: np.ndarray,
    gt: Any,
    lambdas: Sequence[float],
    iterations: int,
) -> list[dict[str, Any]]:
    pts = _backproject(depths, K, poses)
    runs: list[tuple[float, str]] = [(lam, "cg") for lam in lambdas]
    if REFINE_LAMBDA in lambdas:
        runs.append((REFINE_LAMBDA, "gd"))
    out = []
    for lam, method in runs:
        res = refine_mesh(mesh, pts, lam, REFINE_D_MIN_M, iterations, method, gt=gt, params=REFINE_PARAMS)
        out.append(
            {
                "lambda": lam,
                "method": method,
                "d_min_m": REFINE_D_MIN_M,
                "seconds": res.seconds,
                "iterations": [
                    {
                        "iteration": h["iteration"],
                        "energy": h["energy"],
                        "rmse_m": h["rmse_m"],
                        "vertices": h["vertices"],
                    }
                    for h in res.history
                ],
            }
        )
    return out


# ----------------------------------------------------------------------------- output


def _print_methods(console: Console, methods: list[dict[str, Any]]) -> None:
    t = Table(
        title=f"Case study: methods (RMSE eq. 34 to exact GT; F-score @ {FSCORE_THRESHOLD_M * 1e3:.0f} mm; "
        "energy modelled)"
    )
    for col in ("N", "M", "method", "placement", "RMSE mm", "F@5mm", "F@2mm", "seconds", "energy J", "bytes"):
        t.add_column(col, justify="left" if col in ("method", "placement") else "right")
    for r in methods:
        rmse = r["rmse_m"]
        t.add_row(
            str(r["views"]),
            str(r["resolution"][0]),
            r["method"],
            str(r.get("placement", "")),
            "n/a" if rmse is None else f"{rmse * 1e3:.3f}",
            f"{r['fscore']:.3f}",
            f"{r['fscore_2mm']:.3f}",
            f"{r['seconds']:.2f}",
            f"{r['energy_j']:.2f}",
            f"{r['bytes']:,}",
        )
    console.print(t)


def _print_refinement(console: Console, refinement: list[dict[str, Any]]) -> None:
    if not refinement:
        return
    k = max(len(r["iterations"]) for r in refinement)
    t = Table(
        title="Refinement: RMSE (mm) per iteration (seed Table 3; 0 = fused mesh after the d_min merge)"
    )
    t.add_column("λ", justify="right")
    t.add_column("solver")
    for i in range(k):
        t.add_column(str(i), justify="right")
    for r in refinement:
        vals = [f"{it['rmse_m'] * 1e3:.3f}" for it in r["iterations"]]
        t.add_row(f"{r['lambda']:g}", r["method"], *vals, *([""] * (k - len(vals))))
    console.print(t)


def _figures(json_out: Path, methods: list[dict[str, Any]], refinement: list[dict[str, Any]]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[str] = []
    stem = json_out.with_suffix("")
    if refinement:
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for r in refinement:
            its = [h["iteration"] for h in r["iterations"]]
            rm = [h["rmse_m"] * 1e3 for h in r["iterations"]]
            ax.plot(
                its,
                rm,
                marker="o",
                ms=3,
                ls="--" if r["method"] == "gd" else "-",
                label=f"λ={r['lambda']:g} ({r['method']})",
            )
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("RMSE to GT (mm)")
        ax.set_title("Refinement of the fused mesh (noisy turntable, N=10, 256 px)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        p = Path(f"{stem}_refinement.png")
        fig.savefig(p, dpi=120)
        plt.close(fig)
        paths.append(str(p))
    if methods:
        cases = sorted({(r["views"], r["resolution"][0]) for r in methods})
        names = list(dict.fromkeys(r["method"] for r in methods))
        fig, axes = plt.subplots(1, 4, figsize=(15, 4.2))
        metrics = [
            ("rmse_m", "RMSE (mm)", 1e3),
            ("fscore_2mm", "F-score @ 2 mm", 1.0),
            ("energy_j", "energy J (modelled)", 1.0),
            ("bytes", "bytes on the link (KB)", 1e-3),
        ]
        width = 0.8 / max(1, len(names))
        for ax, (key, label, scale) in zip(axes, metrics, strict=True):
            for j, name in enumerate(names):
                vals = []
                for c in cases:
                    row = next(
                        (r for r in methods if r["method"] == name and (r["views"], r["resolution"][0]) == c),
                        None,
                    )
                    v = None if row is None else row.get(key)
                    vals.append(np.nan if v is None else v * scale)
                ax.bar(np.arange(len(cases)) + j * width, vals, width, label=name)
            ax.set_xticks(np.arange(len(cases)) + 0.4 - width / 2)
            ax.set_xticklabels([f"N={a}\n{b}px" for a, b in cases])
            ax.set_title(label)
            if key in ("rmse_m", "energy_j"):
                ax.set_yscale("log")
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(names), fontsize=8)
        fig.tight_layout(rect=(0, 0.08, 1, 1))
        p = Path(f"{stem}_methods.png")
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(str(p))
    return paths


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return common.finite_or_none(float(x))
    return x


def run_casestudy(
    json_out: Path,
    *,
    quick: bool,
    quiet: bool,
    cases: Sequence[CaseConfig] | None = None,
    lambdas: Sequence[float] = TABLE3_LAMBDAS,
    table3_iterations: int = TABLE3_ITERATIONS,
    console: Console | None = None,
) -> dict[str, Any]:
    """Run the case study, print both tables, write the JSON and the PNG figures next to it.

    ``cases`` overrides the (N, M) list (default: :data:`QUICK_CASES` if ``quick`` else
    :data:`FULL_CASES`); the refinement table is computed on the first case.
    """
    from scheduler.profiles import load_profile

    json_out = Path(json_out)
    if console is None:
        console = Console(stderr=True)
        if not console.is_terminal:
            console = Console(stderr=True, width=150)  # tables of 13 columns: not 80 when piped
    cases = tuple(cases) if cases is not None else (QUICK_CASES if quick else FULL_CASES)
    if not cases:
        raise CaseStudyError("the case study needs at least one (views, size_px) case")
    if (
        isinstance(table3_iterations, bool)
        or int(table3_iterations) != table3_iterations
        or table3_iterations < 1
    ):
        raise CaseStudyError(f"table3_iterations must be a positive integer, got {table3_iterations!r}")
    if not all(math.isfinite(float(lam)) and lam >= 0 for lam in lambdas):
        raise CaseStudyError(f"every λ must be a finite number >= 0, got {list(lambdas)}")
    energy = _EnergyModel(load_profile(EDGE_PROFILE), load_profile(CLOUD_PROFILE))
    machine = common.machine_info()
    t_start = time.perf_counter()
    methods: list[dict[str, Any]] = []
    case_infos: list[dict[str, Any]] = []
    refinement: list[dict[str, Any]] = []
    old = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        for i, case in enumerate(cases):
            if not quiet:
                console.print(
                    f"case {i + 1}/{len(cases)}: {case.views} views at {case.size_px}x{case.size_px}"
                )
            rows, info, table3_input = _run_case(case, energy, console, quiet)
            methods.extend(rows)
            case_infos.append(info)
            if i == 0 and lambdas:
                if not quiet:
                    console.print(f"  refinement sweep: λ ∈ {[float(x) for x in lambdas]}")
                refinement = _table3(*table3_input, lambdas, int(table3_iterations))
    finally:
        o3d.utility.set_verbosity_level(old)
    result: dict[str, Any] = {
        "bench": "casestudy",
        "quick": bool(quick),
        "object": cases[0].object,
        "turntable": cases[0].turntable().model_dump(exclude={"views", "size_px"}),
        "grid": {"voxel_size_m": VOXEL_M, "sdf_trunc_m": SDF_TRUNC_M, "depth_max_m": DEPTH_MAX_M},
        "fscore_threshold_m": FSCORE_THRESHOLD_M,
        "rmse_definition": "sqrt(mean d^2), d = exact distance of 50k area-uniform samples of the result "
        "to the GT mesh (seed eq. 34); F-score against the GT surface visible from the views",
        "poses": "calibrated turntable: ground-truth poses for every method except open3d-dense-slam",
        "energy_model": energy.describe(),
        "refine": {
            "lambda": REFINE_LAMBDA,
            "iterations": REFINE_ITERATIONS,
            "d_min_m": REFINE_D_MIN_M,
            "params": REFINE_PARAMS.model_dump(),
            "lambda_choice": "chosen on a synthetic noisy sphere (tests/test_refine.py), not on this object",
        },
        "methods": methods,
        "refinement": refinement,
        "cases": case_infos,
        "machine": machine,
        "wall_s": time.perf_counter() - t_start,
    }
    json_out.parent.mkdir(parents=True, exist_ok=True)
    result["figures"] = _figures(json_out, methods, refinement)
    result = _jsonable(result)
    common.write_json(json_out, result)
    _print_methods(console, methods)
    _print_refinement(console, refinement)
    console.print(
        f"energy is modelled, not measured: {EDGE_PROFILE} edge, {CLOUD_PROFILE} cloud, busy power x "
        "measured seconds / relative_speed + radio J/byte (no RAPL counters are read)",
        highlight=False,
        soft_wrap=True,
    )
    if not quiet:
        console.print(f"wrote {json_out} and {', '.join(result['figures'])}")
    return result
