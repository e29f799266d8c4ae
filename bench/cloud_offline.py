"""Offline replay of the cloud: fragments in, the figures ``edgerecon run`` reports out.

Why: a full ``edgerecon run`` on 7-Scenes takes many minutes on the shared two-core machine and
mixes the edges' odometry, the cloud's loop closure and the pose graph into two numbers (ATE,
F-score). This tool makes the edges' fragments once (``make``: ``EdgePipeline`` per edge, frames
split as ``services.orchestrator`` splits them, each fragment encoded as the edge puts it on the
wire) and then replays them through ``CloudFusion`` (``eval``) in the order a live run delivers
them (round-robin by fragment number, ``try_join`` + ``optimise`` after each fragment as the
service does when its inbox runs empty), and prints where the error comes from:

* ATE of each edge's raw odometry (each part aligned alone) — the floor the cloud starts from;
* ATE over all frames with the poses at the join (no optimisation) and after optimisation;
* every verified loop closure compared with ground truth (translation / rotation error of its
  ``T_a_b``) and the optimiser's verdict on it, so wrong loops that slipped in show up;
* F-score at 5 cm against the pseudo ground truth that ``services.evaluate`` uses, for the
  cloud's mesh and for a mesh fused from the same fragments at ground-truth poses (upper bound).

Usage::

    python -m bench.cloud_offline make --dataset ../shared/data/7scenes-redkitchen --edges 2 \\
        --out /tmp/acc/frags.pkl
    python -m bench.cloud_offline eval --fragments /tmp/acc/frags.pkl \\
        --dataset ../shared/data/7scenes-redkitchen [--params '{"loop_candidates": 5}']

``--fragments`` also takes a run's ``cloud-store/fragments.sqlite`` (stored order is kept).

``fuse --fragments F [--repeats 5]`` times the fusion step alone (every fragment resampled into a
fresh world grid under its edge's pose; no registration, loops or meshing) and prints the best
and median pass, for comparing resampling code on the same fragments; ``--mesh-every N`` also
times the world mesh build (incremental extraction and PLY bytes) after every N fragments.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import pickle
import sqlite3
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cloud_node import kernels
from cloud_node.fusion import CloudFusion, CloudParams
from cloud_node.global_model import GlobalTSDF
from cloud_node.ply import encode_ply
from edge_node.blocks import dequantise
from edge_node.cache import fragment_blocks
from edge_node.pipeline import EdgeParams, EdgePipeline
from edge_node.sources import open_source
from evaluation import ate, mesh_metrics, read_tum_trajectory
from proto import Fragment, decode, encode

__all__ = ["LoopCheck", "OfflineError", "evaluate_fragments", "load_fragments", "main", "make_fragments"]


class OfflineError(ValueError):
    """Bad input to the offline replay (no fragments, unknown file type, no ground truth)."""


# ---------------------------------------------------------------------------------- make
def make_fragments(
    dataset: str, n_edges: int, params: EdgeParams | None = None, frames: int | None = None
) -> dict[str, Any]:
    """Each edge's encoded fragments, as the edge service would send them (local placement).

    Frames are split with ``services.orchestrator.split_frames`` (``frames`` limits the sequence
    first). Returns ``{"dataset", "parts", "fragments": {edge_id: [bytes, ...]}, "seconds"}``.
    """
    from services.orchestrator import split_frames

    n_total = len(open_source(dataset))
    n = min(n_total, frames) if frames else n_total
    parts = split_frames(n, n_edges)
    out: dict[str, list[bytes]] = {}
    t0 = time.perf_counter()
    for i, (start, stop) in enumerate(parts):
        edge_id = f"edge{i}"
        src = open_source(dataset, start=start, stop=stop)
        pipe = EdgePipeline(edge_id, src.intrinsics, params or EdgeParams())
        frags: list[bytes] = []
        count = 0
        for frame in src:
            frags.extend(encode(f) for f in pipe.process(frame))
            count += 1
        last = pipe.finish(frames_total=count)
        if last is not None:
            frags.append(encode(last))
        out[edge_id] = frags
        print(f"{edge_id}: frames {start}..{stop - 1}, {len(frags)} fragments", flush=True)
    return {"dataset": str(dataset), "parts": parts, "fragments": out, "seconds": time.perf_counter() - t0}


def load_fragments(path: str | Path) -> list[Fragment]:
    """Fragments in live arrival order, from a ``make`` pickle or a cloud store (SQLite).

    Pickle: round-robin by fragment number across edges (edges run in parallel at about the same
    rate). Store: the order the cloud stored them in.
    """
    path = Path(path)
    if not path.is_file():
        raise OfflineError(f"{path} does not exist")
    if path.suffix in (".sqlite", ".db"):
        db = sqlite3.connect(str(path))
        rows = db.execute("SELECT payload FROM fragments ORDER BY rowid").fetchall()
        db.close()
        return [decode(r[0], Fragment) for r in rows]
    with open(path, "rb") as fh:
        data = pickle.load(fh)
    per_edge = [[decode(b, Fragment) for b in frags] for frags in data["fragments"].values()]
    order: list[Fragment] = []
    for k in range(max((len(f) for f in per_edge), default=0)):
        order.extend(frags[k] for frags in per_edge if k < len(frags))
    if not order:
        raise OfflineError(f"{path} holds no fragments")
    return order


# ---------------------------------------------------------------------------------- eval
@dataclass
class LoopCheck:
    """One verified loop against ground truth."""

    a: tuple[str, int]
    b: tuple[str, int]
    inter_edge: bool
    join: bool
    accepted: bool | None
    err_m: float  # translation error of T_a_b against GT
    err_deg: float


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


class _GroundTruth:
    def __init__(self, dataset: Path) -> None:
        ts, T = read_tum_trajectory(dataset / "groundtruth.txt")
        self.ts, self.T = ts, T

    def at(self, t_s: float) -> np.ndarray:
        i = int(np.argmin(np.abs(self.ts - t_s)))
        if abs(self.ts[i] - t_s) > 0.02:
            raise OfflineError(f"no ground-truth pose within 20 ms of t={t_s:.3f} s")
        return self.T[i]


def _frag_gt(gt: _GroundTruth, frag: Any) -> np.ndarray:
    """GT ``T_world_frag``: the first frame's GT pose times the inverse of its pose in the fragment."""
    return gt.at(float(frag.timestamps_s[0])) @ np.linalg.inv(frag.T_frag_cam[0])


def _traj(cf: CloudFusion, pose_of: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ts, T, ids = [], [], []
    for em in cf.edges.values():
        for rec in em.fragments.values():
            Tf = pose_of(em, rec)
            if Tf is None:
                continue
            for t, Tc in zip(rec.timestamps_s, rec.T_frag_cam, strict=True):
                ts.append(float(t))
                T.append(Tf @ Tc)
                ids.append(em.edge_id)
    o = np.argsort(ts, kind="stable")
    return np.asarray(ts)[o], np.stack(T)[o], np.asarray(ids)[o]


def _ate(gt: _GroundTruth, ts: np.ndarray, T: np.ndarray) -> float:
    return float(ate(ts, T, gt.ts, gt.T).ate_rmse_m)


def _reference(dataset: Path, cache: Path | None) -> tuple[Any, str]:
    """What ``services.evaluate`` scores against: ``gt_mesh.ply`` if the dataset has one, else
    the surface seen by the ground-truth depth and poses (cached as .npy: it takes a minute)."""
    from services.evaluate import _read_mesh, pseudo_gt_surface

    if (dataset / "gt_mesh.ply").is_file():
        return _read_mesh(dataset / "gt_mesh.ply"), "gt_mesh"
    if cache is not None and cache.is_file():
        return np.load(cache), "pseudo_gt_depth"
    pts = pseudo_gt_surface(dataset)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.save(cache, pts)
    return pts, "pseudo_gt_depth"


def evaluate_fragments(
    fragments: list[Fragment],
    dataset: str | Path,
    params: CloudParams | None = None,
    *,
    join_every: int = 1,
    fscore: bool = True,
    gt_mesh: bool = True,
    reference_cache: Path | None = None,
    mesh_out: Path | None = None,
    log: Any = print,
) -> dict[str, Any]:
    """Replay ``fragments`` through ``CloudFusion`` and measure it (see the module docstring)."""
    dataset = Path(dataset)
    gt = _GroundTruth(dataset)
    cf = CloudFusion(params or CloudParams())
    t0 = time.perf_counter()
    join_seen: dict[str, int] = {}
    for i, frag in enumerate(fragments):
        cf.add_fragment(frag)
        if (i + 1) % join_every == 0:
            cf.try_join()
            cf.optimise()
        for e, em in cf.edges.items():
            if em.joined and e not in join_seen:
                join_seen[e] = i
    cf.try_join()
    cf.optimise()
    seconds = time.perf_counter() - t0
    out: dict[str, Any] = {"fragments": len(fragments), "cloud_seconds": seconds}
    out["joined"] = {e: em.joined for e, em in cf.edges.items()}
    out["joined_after_fragment"] = join_seen

    # Raw odometry: each edge alone, its own frame, aligned alone.
    raw = {}
    for e in cf.edges:
        ts, T, _ = _traj(cf, lambda em, rec, e=e: rec.T_edge_frag if em.edge_id == e else None)
        raw[e] = _ate(gt, ts, T)
    out["ate_raw_odometry_per_edge_m"] = raw
    if all(out["joined"].values()):
        # Poses at the join: T_world_edge · T_edge_frag (the chain, no optimisation).
        ts, T, _ = _traj(cf, lambda em, rec: em.T_world_edge @ rec.T_edge_frag)
        out["ate_joined_unoptimised_m"] = _ate(gt, ts, T)
        ts, T, ids = _traj(cf, lambda em, rec: rec.T_world_frag)
        out["ate_rigid_fragments_m"] = _ate(gt, ts, T)  # every frame moved with its fragment
        ts, T, id_list = cf.trajectory()  # what the cloud writes to trajectory.txt
        ids = np.asarray(id_list)
        out["ate_m"] = _ate(gt, ts, T)
        out["ate_per_edge_m"] = {e: _ate(gt, ts[ids == e], T[ids == e]) for e in cf.edges}
        # The best any alignment of the raw chains could do: each edge's chain aligned alone is
        # raw; the two chains aligned jointly with the join's T_world_edge is "unoptimised".
    # Loop closures against ground truth.
    checks: list[LoopCheck] = []
    for lc in cf.loops:
        if not lc["verified"]:
            continue
        a = cf.edges[lc["a"][0]].fragments[lc["a"][1]]
        b = cf.edges[lc["b"][0]].fragments[lc["b"][1]]
        T_gt = np.linalg.inv(_frag_gt(gt, a)) @ _frag_gt(gt, b)
        # Recover the measured T_a_b from the graph (the entry holds only the verdict).
        checks.append(
            LoopCheck(
                tuple(lc["a"]),
                tuple(lc["b"]),
                lc["inter_edge"],
                bool(lc.get("join")),
                lc["accepted"],
                0.0,
                0.0,
            )
        )
        checks[-1].err_m, checks[-1].err_deg = _loop_error(cf, lc, T_gt)
    out["loops"] = _loop_summary(cf, checks)
    out["optimisations"] = len(cf.optimisations)
    out["optimise_seconds"] = float(sum(o["seconds"] for o in cf.optimisations))
    if fscore and all(out["joined"].values()):
        ref, kind = _reference(dataset, reference_cache)
        out["reference_kind"] = kind
        ts, T, _ = cf.trajectory()
        a = ate(ts, T, gt.ts, gt.T)  # the alignment services.evaluate applies to the mesh
        mesh = cf.mesh()
        if mesh_out is not None:
            import open3d as o3d

            o3d.io.write_triangle_mesh(str(mesh_out), mesh)
        m = mesh_metrics(mesh, ref, threshold_m=0.05, T_ref_rec=a.T_gt_est, reference_kind=kind)
        out["fscore"], out["precision"], out["recall"] = m.fscore, m.precision, m.recall
        if gt_mesh:
            g = cf._new_grid()
            for em in cf.edges.values():
                for rec in em.fragments.values():
                    g.fuse(rec.blocks, _frag_gt(gt, rec))
            m = mesh_metrics(
                g.extract_mesh(cf.params.mesh_weight_threshold),
                ref,
                threshold_m=0.05,
                reference_kind=kind,
            )
            out["fscore_gt_poses"] = m.fscore
            out["precision_gt_poses"], out["recall_gt_poses"] = m.precision, m.recall
    return out


def _loop_error(cf: CloudFusion, lc: dict, T_gt_a_b: np.ndarray) -> tuple[float, float]:
    """Error of the loop's measured ``T_a_b`` (as held by the pose graph) against ground truth."""
    a, b = tuple(lc["a"]), tuple(lc["b"])
    for e in cf.graph.loops.values():
        if (e.key_a, e.key_b) == (a, b):
            D = np.linalg.inv(T_gt_a_b) @ e.T_a_b
            return float(np.linalg.norm(D[:3, 3])), _angle_deg(D[:3, :3])
    return float("nan"), float("nan")


def _loop_summary(
    cf: CloudFusion, checks: list[LoopCheck], wrong_m: float = 0.05, wrong_deg: float = 3.0
) -> dict:
    """Counts of verified loops by kind and verdict, and how many disagree with ground truth."""
    cand = len(cf.loops)
    wrong = [c for c in checks if c.err_m > wrong_m or c.err_deg > wrong_deg]
    err = np.array([c.err_m for c in checks]) if checks else np.zeros(0)
    return {
        "candidates": cand,
        "verified": len(checks),
        "verified_inter_edge": sum(c.inter_edge for c in checks),
        "accepted": sum(c.accepted is True for c in checks),
        "rejected": sum(c.accepted is False for c in checks),
        "wrong_verified": len(wrong),
        "wrong_accepted": sum(c.accepted is True for c in wrong),
        "wrong_rejected": sum(c.accepted is False for c in wrong),
        "right_rejected": sum(c.accepted is False for c in checks if c not in wrong),
        "err_m_median": float(np.median(err)) if len(err) else None,
        "err_m_p90": float(np.percentile(err, 90)) if len(err) else None,
        "err_m_max": float(np.max(err)) if len(err) else None,
        "wrong": [
            {
                "a": c.a,
                "b": c.b,
                "accepted": c.accepted,
                "join": c.join,
                "err_m": round(c.err_m, 3),
                "err_deg": round(c.err_deg, 2),
            }
            for c in wrong
        ],
        "join_loops": [
            {"a": c.a, "b": c.b, "err_m": round(c.err_m, 3), "err_deg": round(c.err_deg, 2)}
            for c in checks
            if c.join
        ],
    }


# ---------------------------------------------------------------------------------- fuse
def time_fusion(
    frags: list[Fragment], repeats: int = 5, block_count: int | None = None, mesh_every: int = 0
) -> dict:
    """The cloud's fusion step alone: every fragment resampled into one fresh world grid under
    its edge's odometry pose (no registration, loops or meshing), ``repeats`` times; the best
    and the median pass, in ms for all and per fragment. Dequantising is done before timing.

    With ``mesh_every`` N > 0 the world mesh is also built after every N fragments as the cloud
    builds it (incremental extraction, then the PLY bytes), timed apart from the fusion: the
    median and the worst build over all passes, and the share of regions re-extracted."""
    if not frags:
        raise OfflineError("no fragments to fuse")
    if repeats < 1:
        raise OfflineError(f"repeats must be at least 1, got {repeats}")
    if mesh_every < 0:
        raise OfflineError(f"mesh_every must be 0 (no meshing) or more, got {mesh_every}")
    f0 = frags[0]
    warm_s = kernels.warm_up()
    posed = []
    for f in frags:
        blocks = dequantise(fragment_blocks(f), f.voxel_size_m, f.block_resolution, f.sdf_trunc_m)
        posed.append((blocks, np.asarray(f.T_edge_frag)))
    passes: list[float] = []
    builds: list[float] = []  # ms per mesh build, every pass
    shares: list[float] = []  # regions re-extracted / regions, per build
    th = CloudParams().mesh_weight_threshold
    for i in range(repeats):
        grid = GlobalTSDF(
            f0.voxel_size_m, f0.block_resolution, f0.sdf_trunc_m, block_count or CloudParams().block_count
        )
        fuse_s = 0.0
        for j, (blocks, T) in enumerate(posed):
            t0 = time.perf_counter()
            grid.fuse(blocks, T)
            fuse_s += time.perf_counter() - t0
            if mesh_every and (j + 1) % mesh_every == 0:
                t0 = time.perf_counter()
                encode_ply(grid.extract_mesh_arrays(th))
                builds.append((time.perf_counter() - t0) * 1e3)
                st = grid.mesh_stats()
                shares.append(st["regions_extracted"] / max(1, st["regions"]))
        passes.append(fuse_s * 1e3)
        print(f"pass {i + 1}/{repeats}: {passes[-1]:.0f} ms", flush=True)
    n = len(frags)
    mesh = {}
    if builds:
        mesh = {
            "mesh_builds": len(builds),
            "mesh_ms_median": float(np.median(builds)),
            "mesh_ms_max": max(builds),
            "mesh_regions_extracted_share_mean": float(np.mean(shares)),
        }
    return mesh | {
        "fragments": n,
        "blocks_mean": float(np.mean([len(b) for b, _ in posed])),
        "compiled": kernels.usable(),
        "warm_up_s": warm_s,
        "fuse_ms_best": min(passes),
        "fuse_ms_median": float(np.median(passes)),
        "per_fragment_ms_best": min(passes) / n,
        "per_fragment_ms_median": float(np.median(passes)) / n,
    }


# ---------------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.cloud_offline", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("make", help="run the edges' pipelines once and pickle their fragments")
    mk.add_argument("--dataset", required=True)
    mk.add_argument("--edges", type=int, default=2)
    mk.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    mk.add_argument("--edge-params", default="{}", help="EdgeParams overrides as JSON")
    mk.add_argument("--out", required=True, type=Path)
    ev = sub.add_parser("eval", help="replay fragments through CloudFusion and measure")
    ev.add_argument("--fragments", required=True, type=Path, help="make's pickle or a fragments.sqlite")
    ev.add_argument("--dataset", required=True, type=Path)
    ev.add_argument("--params", default="{}", help="CloudParams overrides as JSON")
    ev.add_argument("--join-every", type=int, default=1, help="try_join + optimise every N fragments")
    ev.add_argument("--no-fscore", action="store_true")
    ev.add_argument("--no-gt-mesh", action="store_true", help="skip the GT-pose mesh (upper bound)")
    ev.add_argument("--reference-cache", type=Path, default=None, help=".npy cache of the pseudo GT")
    ev.add_argument("--mesh-out", type=Path, default=None)
    ev.add_argument("--json", type=Path, default=None, help="also write the figures here")
    fu = sub.add_parser("fuse", help="time the fusion step alone (fragments into a world grid)")
    fu.add_argument("--fragments", required=True, type=Path, help="make's pickle or a fragments.sqlite")
    fu.add_argument("--repeats", type=int, default=5)
    fu.add_argument(
        "--mesh-every", type=int, default=0, help="also time a mesh build after every N fragments"
    )
    a = ap.parse_args(argv)
    if a.cmd == "fuse":
        out = time_fusion(load_fragments(a.fragments), a.repeats, mesh_every=a.mesh_every)
        print(json.dumps(out, indent=1))
        return 0
    if a.cmd == "make":
        data = make_fragments(a.dataset, a.edges, EdgeParams(**json.loads(a.edge_params)), a.frames)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        with open(a.out, "wb") as fh:
            pickle.dump(data, fh)
        print(f"wrote {a.out} in {data['seconds']:.0f} s")
        return 0
    frags = load_fragments(a.fragments)
    res = evaluate_fragments(
        frags,
        a.dataset,
        CloudParams(**json.loads(a.params)),
        join_every=a.join_every,
        fscore=not a.no_fscore,
        gt_mesh=not a.no_gt_mesh,
        reference_cache=a.reference_cache,
        mesh_out=a.mesh_out,
    )
    text = json.dumps(res, indent=1, default=float)
    print(text)
    if a.json is not None:
        a.json.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
