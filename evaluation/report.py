"""A run's report as one self-contained HTML page with PNG figures (no network, no GUI).

``write_report(run_dir)`` reads what a run leaves behind — ``report.json``, ``config.json``,
``trajectory.txt``, ``mesh.ply`` and, where the run's dataset folder has one,
``groundtruth.txt`` — and writes next to them:

- ``mesh_views.png``: the mesh from four sides (CPU ray casting, :mod:`evaluation.render`);
- ``trajectory.png``: the camera path seen from above, aligned to the ground truth with the
  ATE alignment ``T_gt_est`` when there is one, coloured by edge (or by time), with the
  cloud's loop closures drawn as chords;
- ``stage_timing.png``: per-edge mean milliseconds per frame of every pipeline stage;
- ``network_energy.png``: bytes sent per edge against their raw RGB-D size, energy per node;
- ``report.html``: a summary table, those figures embedded as ``data:`` URIs (so the one file
  can be mailed or archived) and the resolved configuration.

Why matplotlib's object API (``Figure``, not ``pyplot``): it needs no backend selection and no
global state, so a report can be built inside any process, headless. Anything optional that
is missing (no mesh, no ground truth, no stage timings) is skipped with a note on the page.

Loop closures are read from ``report["cloud"]["loop_closures"]``: a list of pairs
``[a, b]`` (or ``{"a": ..., "b": ...}``) where a float is a timestamp in seconds (matched to
the nearest trajectory row) and an int is a row index of ``trajectory.txt``. Frames are
coloured by edge from ``trajectory_edges.txt`` (one edge id per trajectory row) when the run
wrote one, else inferred from the orchestrator's contiguous split of the frames when the
trajectory holds every frame, else coloured by time.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ReportError", "write_report"]

log = logging.getLogger("edgerecon.report")

MESH_VIEWS_PNG = "mesh_views.png"
TRAJECTORY_PNG = "trajectory.png"
STAGE_TIMING_PNG = "stage_timing.png"
NETWORK_ENERGY_PNG = "network_energy.png"
REPORT_HTML = "report.html"
EDGES_SIDECAR = "trajectory_edges.txt"

#: Without a trajectory to estimate it from: the cloud's world is its anchor edge's first
#: camera frame (x right, y down, z forward), so "up" is -y.
_CAMERA_WORLD_UP = (0.0, -1.0, 0.0)


class ReportError(ValueError):
    """The run directory cannot be reported on (no readable ``report.json``)."""


@dataclass
class _Page:
    """What the HTML page collects while the figures are drawn."""

    figures: list[tuple[str, str, str]] = field(default_factory=list)  # (title, png name, caption)
    notes: list[str] = field(default_factory=list)

    def note(self, text: str) -> None:
        log.info("report: %s", text)
        self.notes.append(text)


# ----------------------------------------------------------------------------- inputs


def _read_json(path: Path, page: _Page) -> dict[str, Any] | None:
    if not path.exists():
        page.note(f"{path.name} not found: skipped")
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        page.note(f"{path.name} unreadable ({e}): skipped")
        return None
    if not isinstance(data, dict):
        page.note(f"{path.name} is not a JSON object: skipped")
        return None
    return data


def _dataset_dir(report: dict[str, Any], run_dir: Path) -> Path | None:
    """The run's dataset folder: as recorded, relative to the run, or the demo's ``scene/``."""
    ds = report.get("dataset")
    candidates = []
    if isinstance(ds, str) and ds:
        candidates += [Path(ds), run_dir / ds]
    candidates.append(run_dir / "scene")  # `edgerecon demo --out DIR` renders into DIR/scene
    for c in candidates:
        if (c / "groundtruth.txt").is_file():
            return c
    return None


def _read_edge_labels(run_dir: Path, report: dict[str, Any], n_rows: int) -> tuple[list[str] | None, str]:
    """One edge id per trajectory row, and where they came from (or ``None``)."""
    side = run_dir / EDGES_SIDECAR
    if side.is_file():
        labels = [
            ln.split("#", 1)[0].strip()
            for ln in side.read_text(encoding="utf-8").splitlines()
            if ln.split("#", 1)[0].strip()
        ]
        if len(labels) == n_rows:
            return labels, EDGES_SIDECAR
    per_edge = report.get("per_edge")
    frames = report.get("frames")
    if isinstance(per_edge, dict) and per_edge and isinstance(frames, int) and frames == n_rows:
        # The orchestrator gives edge k the contiguous frames [bounds[k], bounds[k+1]).
        ids = list(per_edge)
        bounds = np.linspace(0, frames, len(ids) + 1).round().astype(int)
        labels = []
        for eid, a, b in zip(ids, bounds[:-1], bounds[1:], strict=True):
            labels += [eid] * int(b - a)
        return labels, "the contiguous split of the frames among the edges"
    return None, ""


# ----------------------------------------------------------------------------- geometry


def _up_from_cameras(T_world_cam: np.ndarray) -> np.ndarray | None:
    """The world's up direction, from cameras held roughly level (their y axis points down)."""
    if len(T_world_cam) == 0:
        return None
    up = -T_world_cam[:, :3, 1].mean(axis=0)
    n = float(np.linalg.norm(up))
    return up / n if n > 0.3 else None


def _plane_axes(up: np.ndarray | None) -> tuple[int, int, int]:
    """``(a, b, vertical)`` axis indices: plot a–b, the plane closest to horizontal."""
    vertical = 2 if up is None else int(np.argmax(np.abs(up)))
    a, b = [i for i in range(3) if i != vertical]
    return a, b, vertical


def _nearest_rows(ts: np.ndarray, query_s: np.ndarray) -> np.ndarray:
    pos = np.clip(np.searchsorted(ts, query_s), 1, len(ts) - 1)
    left = ts[pos - 1]
    right = ts[pos]
    return np.where(np.abs(query_s - left) <= np.abs(right - query_s), pos - 1, pos)


def _loop_pairs(raw: Any, ts: np.ndarray) -> list[tuple[int, int]]:
    """Trajectory row pairs of the loop closures (items that cannot be read are dropped)."""
    out: list[tuple[int, int]] = []
    if isinstance(raw, dict):  # the cloud's summary: {"accepted": n, ..., "pairs": [[t_a, t_b], ...]}
        raw = raw.get("pairs")
    if not isinstance(raw, list) or len(ts) == 0:
        return out
    for item in raw:
        pair = (item.get("a"), item.get("b")) if isinstance(item, dict) else item
        if not isinstance(pair, list | tuple) or len(pair) != 2:
            continue
        rows = []
        for v in pair:
            if isinstance(v, bool) or not isinstance(v, int | float):
                break
            if isinstance(v, int):
                if not 0 <= v < len(ts):
                    break
                rows.append(v)
            elif math.isfinite(v):
                rows.append(int(_nearest_rows(ts, np.array([float(v)]))[0]))
        if len(rows) == 2:
            out.append((rows[0], rows[1]))
    return out


# ----------------------------------------------------------------------------- figures


def _figure(width_in: float, height_in: float) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")


def _crop_common(views: list[np.ndarray], margin_px: int = 12) -> list[np.ndarray]:
    """Crop every view to the union of their non-background boxes (same scale for all views).

    Why: views are framed on the bounding box, which a partial reconstruction fills sparsely.
    """
    fg = np.zeros(views[0].shape[:2], dtype=bool)
    for v in views:
        fg |= np.any(v != v[0, 0], axis=2)
    if not fg.any():
        return views
    rows = np.flatnonzero(fg.any(axis=1))
    cols = np.flatnonzero(fg.any(axis=0))
    h, w = fg.shape
    r0, r1 = max(0, rows[0] - margin_px), min(h, rows[-1] + 1 + margin_px)
    c0, c1 = max(0, cols[0] - margin_px), min(w, cols[-1] + 1 + margin_px)
    return [v[r0:r1, c0:c1] for v in views]


def _mesh_views(run_dir: Path, T_est: np.ndarray | None, page: _Page) -> None:
    import matplotlib.image as mpimg
    import open3d as o3d

    from evaluation.render import render_views

    path = run_dir / "mesh.ply"
    if not path.is_file():
        page.note("mesh.ply not found: no mesh views")
        return
    from evaluation.mesh import ply_vertex_count

    # (Open3D's reader warns on the console about a mesh of no vertices: not read then)
    mesh = (
        o3d.io.read_triangle_mesh(str(path)) if ply_vertex_count(path) != 0 else o3d.geometry.TriangleMesh()
    )
    if len(mesh.triangles) == 0:
        page.note("mesh.ply has no triangles: no mesh views")
        return
    up = _up_from_cameras(T_est) if T_est is not None else None
    up_src = "from the cameras' mean down axis" if up is not None else "the first camera's -y"
    if up is None:
        up = np.asarray(_CAMERA_WORLD_UP)
    views = _crop_common(render_views(mesh, n_views=4, size=(480, 360), up=up))
    rows = [np.concatenate(views[i : i + 2], axis=1) for i in range(0, len(views), 2)]
    mpimg.imsave(run_dir / MESH_VIEWS_PNG, np.concatenate(rows, axis=0))
    page.figures.insert(
        0,
        (
            "Mesh",
            MESH_VIEWS_PNG,
            f"mesh.ply ({len(mesh.vertices):,} vertices, {len(mesh.triangles):,} triangles) from four "
            f"sides, 35° above the horizontal (up {up_src}); back faces culled, so walls seen from "
            "outside are transparent.",
        ),
    )


def _trajectory_figure(
    run_dir: Path,
    report: dict[str, Any],
    ts_est: np.ndarray,
    T_est: np.ndarray,
    dataset: Path | None,
    page: _Page,
) -> None:
    from matplotlib import colormaps

    from evaluation.trajectory import TrajectoryError, ate, read_tum_trajectory

    p_est = T_est[:, :3, 3]
    p_gt = None
    up = _up_from_cameras(T_est)
    frame = "the reconstruction's world (its anchor edge's first camera), not aligned"
    if dataset is None:
        page.note("no dataset folder with groundtruth.txt: trajectory not aligned to ground truth")
    else:
        try:
            ts_gt, T_gt = read_tum_trajectory(dataset / "groundtruth.txt")
            a = ate(ts_est, T_est, ts_gt, T_gt)
            p_est = p_est @ a.T_gt_est[:3, :3].T + a.T_gt_est[:3, 3]
            p_gt = T_gt[:, :3, 3]
            up = _up_from_cameras(T_gt)
            frame = f"the ground-truth world (ATE alignment, RMSE {a.ate_rmse_m * 100:.1f} cm)"
        except (OSError, TrajectoryError) as e:
            page.note(f"trajectory not aligned to ground truth: {e}")
    ia, ib, _vertical = _plane_axes(up)
    names = "xyz"
    fig = _figure(7.0, 6.0)
    ax = fig.add_subplot()
    if p_gt is not None:
        ax.plot(p_gt[:, ia], p_gt[:, ib], color="0.55", lw=2.5, alpha=0.6, label="ground truth", zorder=1)
    labels, src = _read_edge_labels(run_dir, report, len(ts_est))
    if labels is not None:
        cmap = colormaps["tab10"]
        for k, eid in enumerate(dict.fromkeys(labels)):
            sel = np.array([lab == eid for lab in labels])
            ax.scatter(p_est[sel, ia], p_est[sel, ib], s=7, color=cmap(k % 10), label=eid, zorder=3)
        colour_note = f"coloured by edge (from {src})"
    else:
        sc = ax.scatter(p_est[:, ia], p_est[:, ib], s=7, c=ts_est - ts_est[0], cmap="viridis", zorder=3)
        fig.colorbar(sc, ax=ax, label="time since the first frame (s)")
        colour_note = "coloured by time (no per-frame edge ids)"
    ax.plot(p_est[:, ia], p_est[:, ib], color="0.2", lw=0.6, alpha=0.5, zorder=2)
    ax.scatter(p_est[:1, ia], p_est[:1, ib], marker="*", s=150, color="black", label="start", zorder=4)
    cloud = report.get("cloud") if isinstance(report.get("cloud"), dict) else {}
    raw_loops = cloud.get("loop_closures")
    loops = _loop_pairs(raw_loops, ts_est)
    for k, (i, j) in enumerate(loops):
        ax.plot(
            [p_est[i, ia], p_est[j, ia]],
            [p_est[i, ib], p_est[j, ib]],
            color="crimson",
            lw=1.2,
            label="loop closure" if k == 0 else None,
            zorder=5,
        )
    if raw_loops is None:
        loop_note = "no loop closures in the report"
    else:
        loop_note = f"{len(loops)} loop closure(s) drawn"
        if isinstance(raw_loops, list) and len(loops) < len(raw_loops):
            page.note(
                f"{len(raw_loops) - len(loops)} loop closure entries could not be placed on the trajectory"
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{names[ia]} (m)")
    ax.set_ylabel(f"{names[ib]} (m)")
    ax.set_title(f"camera path seen from above ({names[ia]}–{names[ib]} plane)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.savefig(run_dir / TRAJECTORY_PNG)
    page.figures.append(
        (
            "Trajectory",
            TRAJECTORY_PNG,
            f"{len(ts_est)} camera positions in {frame}; {colour_note}; {loop_note}.",
        )
    )


def _stage_figure(run_dir: Path, report: dict[str, Any], page: _Page) -> None:
    from matplotlib import colormaps

    per_edge = report.get("per_edge") if isinstance(report.get("per_edge"), dict) else {}
    data: dict[str, dict[str, float]] = {}
    for eid, e in per_edge.items():
        stages = e.get("stage_ms_total") if isinstance(e, dict) else None
        if not isinstance(stages, dict) or not stages:
            continue
        frames = e.get("frames_done") or 0
        div = float(frames) if isinstance(frames, int | float) and frames > 0 else 1.0
        data[eid] = {str(k): float(v) / div for k, v in stages.items() if isinstance(v, int | float)}
    if not data:
        page.note("no per-stage timings (per_edge[*].stage_ms_total): no timing figure")
        return
    stages = sorted(
        {s for d in data.values() for s in d}, key=lambda s: -max(d.get(s, 0.0) for d in data.values())
    )
    fig = _figure(8.0, 0.9 + 0.45 * len(stages) * max(1, min(len(data), 4)) / 2 + 0.6)
    ax = fig.add_subplot()
    cmap = colormaps["tab10"]
    height = 0.8 / len(data)
    y = np.arange(len(stages), dtype=float)
    for k, (eid, d) in enumerate(data.items()):
        vals = [d.get(s, 0.0) for s in stages]
        ax.barh(y + k * height - 0.4 + height / 2, vals, height=height, color=cmap(k % 10), label=eid)
    ax.set_yticks(y, stages)
    ax.invert_yaxis()
    ax.set_xlabel("mean ms per frame (stage total / frames done)")
    ax.set_title("where the edges' time goes")
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(run_dir / STAGE_TIMING_PNG)
    page.figures.append(
        (
            "Per-stage timing",
            STAGE_TIMING_PNG,
            "Each edge's accumulated stage time divided by its frames done.",
        )
    )


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


def _network_energy_figure(run_dir: Path, report: dict[str, Any], page: _Page) -> None:
    from matplotlib import colormaps

    per_edge = report.get("per_edge") if isinstance(report.get("per_edge"), dict) else {}
    ids = [e for e, v in per_edge.items() if isinstance(v, dict)]
    sent = [_num(per_edge[e].get("bytes_sent")) for e in ids]
    raw = [_num(per_edge[e].get("raw_rgbd_bytes")) for e in ids]
    energy: dict[str, float] = {}
    for e in ids:
        v = _num(per_edge[e].get("energy_j"))
        if v is not None:
            energy[e] = v
    en = report.get("energy") if isinstance(report.get("energy"), dict) else {}
    cloud_j = _num(en.get("cloud_j"))
    if cloud_j is not None:
        energy["cloud"] = cloud_j
    have_bytes = any(v is not None for v in sent)
    if not have_bytes and not energy:
        page.note("no bytes or energy figures per node: no network/energy figure")
        return
    fig = _figure(10.0, 4.2)
    ax_b, ax_e = fig.subplots(1, 2)
    cmap = colormaps["tab10"]
    if have_bytes:
        x = np.arange(len(ids), dtype=float)
        mb_sent = [(v or 0.0) / 1e6 for v in sent]
        ax_b.bar(x - 0.2, mb_sent, width=0.4, color=[cmap(k % 10) for k in range(len(ids))], label="sent")
        if any(v is not None for v in raw):
            mb_raw = [(v or 0.0) / 1e6 for v in raw]
            ax_b.bar(x + 0.2, mb_raw, width=0.4, color="0.8", hatch="//", edgecolor="0.5", label="raw RGB-D")
            for xi, s, r in zip(x, sent, raw, strict=True):
                if s is not None and r:
                    ax_b.annotate(
                        f"{100 * s / r:.1f} %",
                        (xi - 0.2, s / 1e6),
                        ha="center",
                        va="bottom",
                        fontsize=8,
                    )
        ax_b.set_xticks(x, ids)
        ax_b.set_ylabel("MB")
        ax_b.set_title("bytes sent per edge")
        ax_b.legend(fontsize=8)
        ax_b.grid(True, axis="y", alpha=0.3)
    else:
        ax_b.set_axis_off()
        page.note("no bytes_sent per edge")
    if energy:
        names = list(energy)
        colours = [cmap(ids.index(n) % 10) if n in ids else "0.35" for n in names]
        vals = [energy[n] for n in names]
        bars = ax_e.bar(names, vals, color=colours)
        ax_e.bar_label(bars, labels=[f"{v:,.1f} J" for v in vals], fontsize=8)
        positive = [v for v in vals if v > 0]
        # A cloud server's idle power dwarfs the edges': a log axis keeps both readable.
        if positive and len(positive) == len(vals) and max(vals) > 50 * min(vals):
            ax_e.set_yscale("log")
        source = en.get("energy_source") or "modelled"
        ax_e.set_ylabel("J")
        ax_e.set_title(f"energy per node ({source})")
        ax_e.grid(True, axis="y", alpha=0.3)
    else:
        ax_e.set_axis_off()
        page.note("no energy figures per node")
    fig.savefig(run_dir / NETWORK_ENERGY_PNG)
    page.figures.append(
        (
            "Network and energy",
            NETWORK_ENERGY_PNG,
            "Bytes each edge sent (labels: share of its raw RGB-D frames) and each node's energy. "
            "Energy is modelled from device profiles and measured busy times unless marked measured.",
        )
    )


# ----------------------------------------------------------------------------- HTML


def _fmt(v: Any, unit: str = "", digits: int = 3) -> str | None:
    if v is None:
        return None
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}{unit}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return None
        a = abs(v)
        if a >= 1000:
            return f"{v:,.0f}{unit}"
        if a >= 10:
            return f"{v:.1f}{unit}"
        if a >= 1:
            return f"{v:.2f}{unit}"
        return f"{v:.{digits}g}{unit}"
    return str(v)


def _summary_rows(report: dict[str, Any]) -> list[tuple[str, str]]:
    rows: list[tuple[str, str | None]] = []
    d = report.get
    rows += [
        ("dataset", _fmt(d("dataset"))),
        ("frames", _fmt(d("frames"))),
        ("edges", _fmt(d("edges"))),
        ("wall time", _fmt(_num(d("seconds")), " s")),
    ]
    acc = d("accuracy") if isinstance(d("accuracy"), dict) else {}
    cm = 100.0
    for key, label, scale, unit in (
        ("ate_rmse_m", "ATE RMSE", cm, " cm"),
        ("rpe_trans_rmse_m", "RPE translation RMSE", cm, " cm"),
        ("rpe_rot_rmse_deg", "RPE rotation RMSE", 1.0, "°"),
        ("accuracy_m", "accuracy (rec → ref)", cm, " cm"),
        ("completeness_m", "completeness (ref → rec)", cm, " cm"),
        ("chamfer_m", "Chamfer", cm, " cm"),
        ("precision", "precision", 1.0, ""),
        ("recall", "recall", 1.0, ""),
        ("fscore", "F-score", 1.0, ""),
        ("rmse_m", "surface RMSE", cm, " cm"),
        ("iou", "voxel IoU", 1.0, ""),
    ):
        v = _num(acc.get(key))
        rows.append((label, _fmt(v * scale, unit) if v is not None else None))
    if acc.get("threshold_m") is not None:
        rows.append(("F-score threshold", _fmt(_num(acc.get("threshold_m")) * cm, " cm")))
    rows.append(("reference surface", _fmt(acc.get("reference_kind"))))
    net = d("network") if isinstance(d("network"), dict) else {}
    rows.append(("bytes sent (all edges)", _fmt(net.get("bytes_total"), " B")))
    rows.append(("raw RGB-D bytes", _fmt(net.get("raw_rgbd_bytes"), " B")))
    ratio = _num(net.get("ratio_to_raw"))
    rows.append(("sent / raw", _fmt(ratio * 100.0, " %") if ratio is not None else None))
    en = d("energy") if isinstance(d("energy"), dict) else {}
    src = en.get("energy_source") or "modelled"
    rows.append((f"energy, total ({src})", _fmt(_num(en.get("total_j")), " J")))
    rows.append(("energy-delay product", _fmt(_num(en.get("edp_js")), " J·s")))
    cloud = d("cloud") if isinstance(d("cloud"), dict) else {}
    rec, fused = cloud.get("fragments_received"), cloud.get("fragments_fused")
    if rec is not None or fused is not None:
        rows.append(("fragments received / fused", f"{_fmt(rec) or '?'} / {_fmt(fused) or '?'}"))
    for q in ("p50", "p95"):
        rows.append((f"fragment → mesh {q}", _fmt(_num(cloud.get(f"fragment_to_mesh_ms_{q}")), " ms")))
    edges = cloud.get("edges") if isinstance(cloud.get("edges"), dict) else {}
    if edges:
        joined = [e for e, v in edges.items() if isinstance(v, dict) and v.get("joined")]
        rows.append(("edges in the world frame", ", ".join(joined) or "none"))
    lc = cloud.get("loop_closures")
    if isinstance(lc, list):
        rows.append(("loop closures", _fmt(len(lc))))
    elif isinstance(lc, dict):
        rows.append(("loop closures accepted / rejected", f"{lc.get('accepted')} / {lc.get('rejected')}"))
    return [(k, v) for k, v in rows if v is not None]


_EDGE_COLUMNS = (
    ("profile", "profile", ""),
    ("placement", "placement", ""),
    ("fps", "fps", ""),
    ("frame_ms_p50", "p50 ms", ""),
    ("frame_ms_p95", "p95 ms", ""),
    ("frames_done", "frames", ""),
    ("frames_lost", "lost", ""),
    ("keyframes", "keyframes", ""),
    ("fragments", "fragments", ""),
    ("bytes_sent", "bytes sent", ""),
    ("energy_j", "energy J", ""),
)


def _edge_table(report: dict[str, Any]) -> str:
    per_edge = report.get("per_edge") if isinstance(report.get("per_edge"), dict) else {}
    if not per_edge:
        return ""
    head = "".join(f"<th>{html.escape(label)}</th>" for _, label, _ in _EDGE_COLUMNS)
    body = []
    for eid, e in per_edge.items():
        e = e if isinstance(e, dict) else {}
        cells = "".join(
            f"<td>{html.escape(_fmt(e.get(key), unit) or '–')}</td>" for key, _, unit in _EDGE_COLUMNS
        )
        body.append(f"<tr><th>{html.escape(str(eid))}</th>{cells}</tr>")
    return f'<table class="edges"><tr><th>edge</th>{head}</tr>{"".join(body)}</table>'


_CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; margin: 0; color: #1d2329;
       background: #f6f7f9; }
header { background: #1d2b3a; color: #fff; padding: 14px 24px; }
header h1 { margin: 0; font-size: 20px; } header p { margin: 2px 0 0; color: #b9c6d3; font-size: 12px; }
main { padding: 16px 24px; }
.hero { display: flex; gap: 20px; align-items: flex-start; }
.hero .summary { flex: 0 0 330px; }
.hero .mesh { flex: 1 1 auto; min-width: 0; }
section { background: #fff; border: 1px solid #dde2e7; border-radius: 6px; padding: 12px 16px;
          margin-bottom: 16px; }
h2 { font-size: 15px; margin: 0 0 8px; }
table { border-collapse: collapse; width: 100%; font-size: 13px; }
th, td { text-align: left; padding: 3px 6px; border-bottom: 1px solid #edf0f2; }
td { text-align: right; font-variant-numeric: tabular-nums; }
table.edges { font-size: 12px; } table.edges td, table.edges th { white-space: nowrap; }
img { max-width: 100%; height: auto; display: block; }
#fig-mesh { width: 100%; }
.caption { color: #56626e; font-size: 12px; margin: 6px 0 0; }
pre { background: #f3f5f7; padding: 10px; overflow: auto; font-size: 12px; max-height: 600px; }
.notes li { color: #7a5b00; }
"""


def _img_tag(run_dir: Path, name: str, element_id: str) -> str:
    data = base64.b64encode((run_dir / name).read_bytes()).decode("ascii")
    return f'<img id="{element_id}" alt="{html.escape(name)}" src="data:image/png;base64,{data}">'


def _html(
    run_dir: Path, report: dict[str, Any], config: dict[str, Any] | None, page: _Page, elapsed_s: float
) -> str:
    rows = "".join(
        f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in _summary_rows(report)
    )
    figs = list(page.figures)
    mesh_html = '<p class="caption">no mesh image (see the notes below)</p>'
    if figs and figs[0][1] == MESH_VIEWS_PNG:
        _, name, caption = figs.pop(0)
        mesh_html = f'{_img_tag(run_dir, name, "fig-mesh")}<p class="caption">{html.escape(caption)}</p>'
    sections = []
    for title, name, caption in figs:
        fid = "fig-" + name.removesuffix(".png").replace("_", "-")
        sections.append(
            f"<section><h2>{html.escape(title)}</h2>{_img_tag(run_dir, name, fid)}"
            f'<p class="caption">{html.escape(caption)}</p></section>'
        )
    edge_table = _edge_table(report)
    if edge_table:
        sections.insert(0, f"<section><h2>Edges</h2>{edge_table}</section>")
    if page.notes:
        items = "".join(f"<li>{html.escape(n)}</li>" for n in page.notes)
        sections.append(f'<section class="notes"><h2>Notes</h2><ul>{items}</ul></section>')
    cfg_text = (
        json.dumps(config, indent=2, sort_keys=False) if config is not None else "config.json not found"
    )
    sections.append(f"<section><h2>Resolved configuration</h2><pre>{html.escape(cfg_text)}</pre></section>")
    sections.append(
        "<section><h2>report.json</h2><details><summary>all figures as written by the run</summary>"
        f"<pre>{html.escape(json.dumps(report, indent=2))}</pre></details></section>"
    )
    stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime())
    title = f"edgerecon run — {run_dir.resolve().name}"
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>{html.escape(title)}</h1><p>{html.escape(str(run_dir.resolve()))} · built {stamp} "
        f"in {elapsed_s:.1f} s</p></header><main>"
        f'<div class="hero"><section class="summary"><h2>Summary</h2><table>{rows}</table></section>'
        f'<section class="mesh"><h2>Mesh</h2>{mesh_html}</section></div>'
        f"{''.join(sections)}</main></body></html>\n"
    )


# ----------------------------------------------------------------------------- entry point


def _guarded(page: _Page, what: str, fn: Any, *args: Any) -> None:
    """Draw one figure; a failure becomes a note, because one bad input must not lose the report."""
    try:
        fn(*args)
    except Exception as e:
        log.warning("report: %s failed", what, exc_info=True)
        page.note(f"{what} failed: {type(e).__name__}: {e}")


def write_report(run_dir: Path) -> Path:
    """Write the PNG figures and ``report.html`` into ``run_dir``; returns the HTML path.

    Raises :class:`ReportError` if ``run_dir/report.json`` is missing or not a JSON object;
    everything else that is missing or unreadable is skipped with a note on the page.
    """
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    page = _Page()
    rj = run_dir / "report.json"
    if not rj.is_file():
        raise ReportError(f"{rj} not found: is {run_dir} a run directory?")
    try:
        report = json.loads(rj.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ReportError(f"{rj} is not readable JSON: {e}") from None
    if not isinstance(report, dict):
        raise ReportError(f"{rj} must hold a JSON object, got {type(report).__name__}")
    config = _read_json(run_dir / "config.json", page)

    ts_est = T_est = None
    traj = run_dir / "trajectory.txt"
    if traj.is_file():
        from evaluation.trajectory import TrajectoryError, read_tum_trajectory

        try:
            ts_est, T_est = read_tum_trajectory(traj)
        except (OSError, TrajectoryError) as e:
            page.note(f"trajectory.txt unreadable: {e}")
        if ts_est is not None and len(ts_est) == 0:
            page.note("trajectory.txt is empty: no trajectory figure")
            ts_est = T_est = None
    else:
        page.note("trajectory.txt not found: no trajectory figure")

    _guarded(page, "mesh views", _mesh_views, run_dir, T_est, page)
    if ts_est is not None and T_est is not None:
        _guarded(
            page,
            "trajectory figure",
            _trajectory_figure,
            run_dir,
            report,
            ts_est,
            T_est,
            _dataset_dir(report, run_dir),
            page,
        )
    _guarded(page, "timing figure", _stage_figure, run_dir, report, page)
    _guarded(page, "network/energy figure", _network_energy_figure, run_dir, report, page)

    out = run_dir / REPORT_HTML
    tmp = run_dir / f".{REPORT_HTML}.tmp"
    tmp.write_text(_html(run_dir, report, config, page, time.perf_counter() - t0), encoding="utf-8")
    tmp.replace(out)
    return out
