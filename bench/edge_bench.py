"""Issue 3: edgerecon's edge pipeline alone against Open3D's dense SLAM loop, on the same frames.

One process, no Zenoh: edgerecon's side is ``EdgePipeline`` (tracking + fragment fusion + ORB +
packing) with each closed fragment encoded exactly as the edge service would put it on the wire;
its map is those fragments decoded and fused by the cloud's ``CloudFusion`` in-process (one
edge, so it is the anchor and nothing needs registering). The baseline is
:mod:`bench.open3d_baseline`. The two run one after the other, never at once, because Open3D's
kernels use every core and two runs side by side would slow each other down.

Figures per side (both scored by :func:`bench.common.score` against the same reference):
``fps`` = frames / the sum of the per-frame times (edgerecon's also includes closing the last
fragment; neither includes reading the images, which both get decoded in advance of the timer);
``bytes_per_s`` = encoded fragment bytes per second of camera time at the source's frame rate
(Open3D ships nothing: 0); ``energy_j_per_frame`` = the bench host's modelled active power × the
mean frame time (measured RAPL joules beside it where the machine has counters).
"""

from __future__ import annotations

import os

# OpenBLAS threads fight Open3D's kernels for the two cores (design notes): the timed code runs
# with one. This must happen before numpy is first imported (the CLI imports this module first).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from rich.console import Console

import bench.common as common
from bench.open3d_baseline import Open3DSlamParams, Open3DSlamResult, run_open3d_slam
from edge_node.sources import FrameSource

__all__ = [
    "EdgeReconRun",
    "baseline_params_like",
    "open3d_side",
    "run_edge_bench",
    "run_edgerecon_inprocess",
]

ENERGY_PROFILE = "bench-host"


@dataclass
class EdgeReconRun:
    """What the in-process edgerecon run produced."""

    frame_ms: np.ndarray
    cpu_ms: np.ndarray
    finish_ms: float
    fragment_bytes: list[int]
    png_jpeg_bytes: list[int]
    timestamps_s: np.ndarray
    T_world_cam: np.ndarray
    mesh: o3d.geometry.TriangleMesh = field(repr=False)
    frames_integrated: int
    pipeline_stats: dict[str, Any]
    frames_lost: int
    frames_recovered: int
    keyframes: int
    stage_ms_total: dict[str, float]
    cloud_fuse_s: float
    mesh_s: float

    @property
    def total_s(self) -> float:
        return (float(self.frame_ms.sum()) + self.finish_ms) / 1e3


def run_edgerecon_inprocess(
    src: FrameSource,
    settings: Any,
    *,
    on_frame: Any = None,
    png_jpeg_depth_scale: float | None = None,
) -> EdgeReconRun:
    """Edge pipeline + wire encoding per frame (timed), then cloud fusion of the fragments.

    ``png_jpeg_depth_scale`` set: every frame is also JPEG/PNG-encoded (outside the timer) to
    measure what shipping frames instead of fragments would cost.
    """
    from cloud_node.fusion import CloudFusion
    from edge_node.cache import FragmentResolver
    from edge_node.pipeline import EdgePipeline
    from proto import Fragment, decode, encode

    es = settings.edge
    limits = settings.limits()
    pipe = EdgePipeline(es.id, src.intrinsics, es.params)
    payloads: list[bytes] = []
    frame_ms: list[float] = []
    cpu_ms: list[float] = []
    png_jpeg: list[int] = []
    for i in range(len(src)):
        frame = src.frame(i)  # decoded before the timer: image I/O is not the pipeline's work
        if png_jpeg_depth_scale is not None:
            png_jpeg.append(common.png_jpeg_frame_bytes(frame, png_jpeg_depth_scale))
        t0, c0 = time.perf_counter(), time.process_time()
        for frag in pipe.process(frame):
            payloads.append(encode(frag, limits=limits))
        frame_ms.append((time.perf_counter() - t0) * 1e3)
        cpu_ms.append((time.process_time() - c0) * 1e3)
        if on_frame is not None:
            on_frame(i, frame_ms[-1])
    t0 = time.perf_counter()
    last = pipe.finish()
    if last is not None:
        payloads.append(encode(last, limits=limits))
    finish_ms = (time.perf_counter() - t0) * 1e3

    t0 = time.perf_counter()
    cloud = CloudFusion(settings.cloud.params)
    # The cloud side of the edge cache: references to earlier fragments' blocks resolved.
    resolver = FragmentResolver(es.params.cache_window_fragments)
    for p in payloads:
        cloud.add_fragment(resolver.expand(decode(p, Fragment, limits=limits)))
    cloud_fuse_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    mesh = cloud.mesh()
    mesh_s = time.perf_counter() - t0
    # One edge: it is the anchor, so these are T_edge_frag @ T_frag_cam, in its first camera's frame.
    ts, T, _ = cloud.trajectory()
    st = pipe.stats
    return EdgeReconRun(
        frame_ms=np.asarray(frame_ms, np.float64),
        cpu_ms=np.asarray(cpu_ms, np.float64),
        finish_ms=finish_ms,
        fragment_bytes=[len(p) for p in payloads],
        png_jpeg_bytes=png_jpeg,
        timestamps_s=ts,
        T_world_cam=T,
        mesh=mesh,
        frames_integrated=st.frames_integrated,
        pipeline_stats=st.as_dict(),
        frames_lost=st.frames_lost,
        frames_recovered=st.frames_recovered,
        keyframes=st.keyframes,
        stage_ms_total=dict(st.stage_ms),
        cloud_fuse_s=cloud_fuse_s,
        mesh_s=mesh_s,
    )


def local_mesh(src: FrameSource, T_world_cam: np.ndarray, settings: Any) -> o3d.geometry.TriangleMesh:
    """Every frame fused at full resolution, unquantised, at edgerecon's own poses, in-process.

    What the issue compares the cloud mesh against: the same frames and poses fused locally,
    so the F-score gap is what fragments cost (quantisation, keyframe selection, the
    integration resolution, colour band), not tracking.
    """
    from edge_node.fusion import FragmentVolume

    fp = settings.edge.params.fusion.model_copy(update={"block_count": 400_000})
    vol = FragmentVolume(fp)
    K = src.intrinsics.matrix()
    for i in range(min(len(src), len(T_world_cam))):
        f = src.frame(i)
        vol.integrate(f.depth_m, f.color, K, T_world_cam[i])
    return vol.mesh(settings.cloud.params.mesh_weight_threshold)


def baseline_params_like(settings: Any) -> Open3DSlamParams:
    """The Open3D loop on edgerecon's grid and depth range (voxel, truncation, depth limits)."""
    fp = settings.edge.params.fusion
    tp = settings.edge.params.tracking
    return Open3DSlamParams(
        voxel_size_m=fp.voxel_size_m,
        block_resolution=fp.block_resolution,
        sdf_trunc_m=fp.sdf_trunc_m,
        depth_max_m=min(fp.depth_max_m, tp.depth_max_m),
        depth_diff_m=tp.depth_diff_m,
        min_fitness=tp.min_fitness,
        max_translation_m=tp.max_translation_m,
        max_rotation_deg=tp.max_rotation_deg,
    )


def _timing(frame_ms: np.ndarray, cpu_ms: np.ndarray, total_s: float, n: int) -> dict[str, float]:
    """Wall-clock figures, plus CPU time (all threads): on a shared machine the wall clock
    depends on the others' load, CPU time much less, so it says what the work itself costs."""
    return {
        "fps": n / total_s if total_s > 0 else None,
        "cpu_ms_per_frame": float(cpu_ms.mean()),
        "frame_ms_mean": float(frame_ms.mean()),
        "frame_ms_p50": common.percentile_ms(frame_ms, 50),
        "frame_ms_p95": common.percentile_ms(frame_ms, 95),
        "frame_ms_max": float(frame_ms.max()),
        "seconds_processing": total_s,
    }


def _energy(p_active_w: float, total_s: float, n: int, measured_j: float | None) -> dict[str, Any]:
    return {
        "energy_j_per_frame": p_active_w * total_s / n,
        "energy_source": "modelled",
        "energy_model": f"profile '{ENERGY_PROFILE}': p_active_w {p_active_w} W x processing time",
        "energy_j_per_frame_measured": None if measured_j is None else measured_j / n,
    }


def open3d_side(
    o3: Open3DSlamResult,
    src: FrameSource,
    ref: common.Reference,
    *,
    p_active_w: float,
    raw_bytes_per_s: float,
    png_jpeg_bytes_per_s: float | None,
    measured_j: float | None,
    n_samples: int = 200_000,
) -> dict[str, Any]:
    """The Open3D baseline's figures (shared by both benchmarks)."""
    n = o3.frames
    total_s = float(o3.frame_ms.sum()) / 1e3
    fit = o3.fitness[np.isfinite(o3.fitness)]
    return {
        "frames": n,
        "frames_integrated": o3.frames_integrated,
        "lost_frames": o3.lost_frames,
        "tracking_lost": o3.tracking_lost,
        "lost_reasons": {str(k): v for k, v in list(o3.lost_reasons.items())[:20]},
        **_timing(o3.frame_ms, o3.cpu_ms, total_s, n),
        **common.score(o3.timestamps_s, o3.T_world_cam, o3.mesh, src, ref, n_samples=n_samples),
        "bytes_per_s": 0.0,
        "bytes_note": "single process: ships nothing",
        "raw_bytes_per_s": raw_bytes_per_s,
        "png_jpeg_bytes_per_s": png_jpeg_bytes_per_s,
        **_energy(p_active_w, total_s, n, measured_j),
        "fitness_p50": float(np.median(fit)) if fit.size else None,
        "init_s": o3.init_s,
        "mesh_s": o3.mesh_s,
        "blocks": o3.blocks,
        "params": o3.params.model_dump(),
    }


def ratios(e: dict[str, Any], o: dict[str, Any]) -> dict[str, Any]:
    """edgerecon / open3d for each comparable figure; bytes against raw and JPEG+PNG instead."""
    out: dict[str, Any] = {
        k: common.ratio(e.get(k), o.get(k))
        for k in (
            "fps",
            "frame_ms_p50",
            "frame_ms_p95",
            "cpu_ms_per_frame",
            "ate_rmse_m",
            "fscore",
            "energy_j_per_frame",
        )
    }
    out["bytes_per_s"] = None
    out["bytes_note"] = "Open3D ships 0 bytes: no ratio; edgerecon's bytes against raw and JPEG+PNG below"
    out["edgerecon_bytes_vs_raw"] = common.ratio(e.get("bytes_per_s"), e.get("raw_bytes_per_s"))
    out["edgerecon_bytes_vs_png_jpeg"] = common.ratio(e.get("bytes_per_s"), e.get("png_jpeg_bytes_per_s"))
    return out


def run_edge_bench(
    dataset: str,
    json_out: Path,
    *,
    frames: int | None = None,
    quiet: bool = False,
    settings: Any = None,
    console: Console | None = None,
    n_samples: int = 200_000,
) -> dict[str, Any]:
    """Run both systems on the dataset's first ``frames`` frames; print, write and return the figures.

    ``settings`` (a ``services.config.Settings``; default: defaults + ``EDGERECON_*`` environment)
    gives edgerecon's edge/cloud parameters and, through them, the baseline's grid.
    ``n_samples``: surface samples per side for the F-score (``services.evaluate``'s default).
    """
    from scheduler.profiles import load_profile
    from services.config import load_settings

    console = console or Console(stderr=True)
    settings = settings or load_settings()
    src = common.open_frames(dataset, frames)
    machine = common.machine_info()
    profile = load_profile(ENERGY_PROFILE)
    n = len(src)
    K = src.intrinsics
    fps_src = float(src.fps_hz)
    camera_s = n / fps_src
    raw_bps = common.raw_rgbd_bytes_per_frame(K.width, K.height) * fps_src
    meter = common.EnergyMeter()
    load_before = list(machine["loadavg_1_5_15"])

    with common.progress_bar(console, quiet) as prog:
        te = prog.add_task("edgerecon", total=n, info="")
        meter.start()
        er = run_edgerecon_inprocess(
            src,
            settings,
            on_frame=lambda i, ms: prog.update(te, completed=i + 1, info=f"{ms:6.1f} ms"),
            png_jpeg_depth_scale=common.source_depth_scale(src),
        )
        e_measured_j = meter.stop()
        to = prog.add_task("open3d", total=n, info="")
        meter.start()
        o3 = run_open3d_slam(
            (src.frame(i) for i in range(n)),
            K,
            baseline_params_like(settings),
            on_frame=lambda i, ms: prog.update(to, completed=i + 1, info=f"{ms:6.1f} ms"),
        )
        o_measured_j = meter.stop()
        ts = prog.add_task("scoring", total=None, info="reference surface")
        ref = common.load_reference(dataset, src)
        prog.update(ts, info="edgerecon")
        e_score = common.score(er.timestamps_s, er.T_world_cam, er.mesh, src, ref, n_samples=n_samples)
        prog.update(ts, info="local fusion of the same frames")
        local_score = common.score(
            er.timestamps_s,
            er.T_world_cam,
            local_mesh(src, er.T_world_cam, settings),
            src,
            ref,
            n_samples=n_samples,
        )
        prog.update(ts, info="open3d")
        png_jpeg_bps = float(np.mean(er.png_jpeg_bytes)) * fps_src if er.png_jpeg_bytes else None
        o = open3d_side(
            o3,
            src,
            ref,
            p_active_w=profile.p_active_w,
            raw_bytes_per_s=raw_bps,
            png_jpeg_bytes_per_s=png_jpeg_bps,
            measured_j=o_measured_j,
            n_samples=n_samples,
        )

    fragment_bytes = int(sum(er.fragment_bytes))
    e = {
        "frames": n,
        "frames_integrated": er.frames_integrated,
        "frames_skipped": er.pipeline_stats["frames_skipped"],
        "fscore_local_same_frames": local_score.get("fscore"),
        "fscore_cloud_minus_local": (
            None
            if e_score.get("fscore") is None or local_score.get("fscore") is None
            else e_score["fscore"] - local_score["fscore"]
        ),
        "fragments_motion_closed": er.pipeline_stats["fragments_motion_closed"],
        "fragments_budget_closed": er.pipeline_stats["fragments_budget_closed"],
        "edge_params": settings.edge.params.model_dump(),
        "cache_accesses": er.pipeline_stats["cache_accesses"],
        "cache_hits": er.pipeline_stats["cache_hits"],
        "cache_hit_ratio": er.pipeline_stats["cache_hit_ratio"],
        "cache_bytes_saved_raw": er.pipeline_stats["cache_bytes_saved_raw"],
        "lost_frames": er.frames_lost,
        "frames_recovered": er.frames_recovered,
        **_timing(er.frame_ms, er.cpu_ms, er.total_s, n),
        **e_score,
        "trajectory_frames": len(er.timestamps_s),
        "bytes_per_s": fragment_bytes / camera_s,
        "bytes_total": fragment_bytes,
        "fragments": len(er.fragment_bytes),
        "fragment_bytes_mean": fragment_bytes / max(1, len(er.fragment_bytes)),
        "raw_bytes_per_s": raw_bps,
        "png_jpeg_bytes_per_s": png_jpeg_bps,
        **_energy(profile.p_active_w, er.total_s, n, e_measured_j),
        "radio_j_per_frame": profile.radio_j_per_byte * fragment_bytes / n,
        "keyframes": er.keyframes,
        "stage_ms_total": er.stage_ms_total,
        "finish_ms": er.finish_ms,
        "cloud_fuse_s": er.cloud_fuse_s,
        "mesh_s": er.mesh_s,
    }
    machine["loadavg_1_5_15_before"] = load_before
    machine["loadavg_1_5_15_after"] = list(os.getloadavg())
    result: dict[str, Any] = {
        "bench": "edge",
        "dataset": str(dataset),
        "frames": n,
        "source_fps_hz": fps_src,
        "resolution": [K.width, K.height],
        "reference": {"kind": ref.kind, "what": ref.source},
        "edgerecon": common.json_safe(e),
        "open3d": common.json_safe(o),
        "ratios": {},
        "machine": machine,
    }
    result["ratios"] = ratios(result["edgerecon"], result["open3d"])
    common.write_json(json_out, result)
    common.print_side_by_side(
        result,
        f"edge pipeline vs Open3D dense SLAM: {dataset}, {n} frames at {K.width}x{K.height}",
        extra_rows=[
            ("edgerecon bytes / raw", common.fmt(result["ratios"]["edgerecon_bytes_vs_raw"], ".4f")),
            (
                "edgerecon bytes / JPEG+PNG",
                common.fmt(result["ratios"]["edgerecon_bytes_vs_png_jpeg"], ".3f"),
            ),
        ],
    )
    if not quiet:
        console.print(f"wrote {json_out}")
    return result
