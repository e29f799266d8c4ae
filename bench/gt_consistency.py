"""``edgerecon bench gt-consistency``: do a dataset's ground-truth poses agree with its depth?

For three kinds of frame pairs (``evaluation.gt_consistency`` explains the check):

* ``adjacent``: a frame apart, the noise floor of the check on this data;
* ``fragment``: ``fragment_gap`` frames apart (default: the first and last frame of an edge's
  fragment, ``EdgeParams().fragment_frames - 1``);
* ``revisit``: at least ``min_gap`` frames apart and posed within 0.3 m / 15° by the ground
  truth: the camera came back, which is what a loop closure measures.

it prints how far point-to-plane ICP, started from the ground-truth relative pose, moves it and
whether the depth fits better there; the JSON holds every pair. This tells whether ATE against
the dataset's poses can reward a reconstruction for agreeing with the depth, before tuning one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from bench.common import BenchError, json_safe, open_frames, progress_bar, write_json
from edge_node.pipeline import EdgeParams
from evaluation.gt_consistency import check_pair, gap_pairs, revisit_pairs, summarise

__all__ = ["run_gt_consistency"]


def run_gt_consistency(
    dataset: str,
    json_out: Path | None = None,
    *,
    pairs: int = 30,
    min_gap: int = 150,
    fragment_gap: int | None = None,
    frames: int | None = None,
    seed: int = 0,
    quiet: bool = False,
    console: Console | None = None,
) -> dict[str, Any]:
    """Check ``pairs`` pairs of each kind; print a table, write ``json_out``, return the figures:
    ``{"dataset", "frames", "kinds": {kind: {"summary": {...}, "pairs": [...]}}}``."""
    console = console or Console(stderr=True, quiet=quiet)
    if fragment_gap is None:
        fragment_gap = EdgeParams().fragment_frames - 1
    if pairs < 1 or min_gap < 2 or fragment_gap < 1:
        raise BenchError(
            f"need --pairs >= 1, --min-gap >= 2, a fragment gap >= 1; got {pairs}, {min_gap}, {fragment_gap}"
        )
    src = open_frames(dataset, frames)
    _, T_gt = src.ground_truth()
    if len(T_gt) != len(src):
        raise BenchError(
            f"{dataset}: {len(T_gt)} ground-truth poses for {len(src)} frames; every frame needs one"
        )
    K = src.intrinsics.matrix()
    kinds = {
        "adjacent": gap_pairs(len(src), 1, pairs),
        "fragment": gap_pairs(len(src), fragment_gap, pairs),
        "revisit": revisit_pairs(T_gt, pairs, min_gap=min_gap, seed=seed),
    }
    out: dict[str, Any] = {"dataset": str(dataset), "frames": len(src), "kinds": {}}
    with progress_bar(console, quiet) as bar:
        for kind, idx in kinds.items():
            task = bar.add_task(kind, total=len(idx), info="")
            checks = []
            for i, j in idx:
                fi, fj = src.frame(i), src.frame(j)
                checks.append(check_pair(fi.depth_m, fj.depth_m, K, T_gt[i], T_gt[j], i=i, j=j))
                bar.update(task, advance=1, info=f"{i}-{j}: {checks[-1].shift_m * 100:.1f} cm")
            out["kinds"][kind] = {"summary": summarise(checks), "pairs": [c.as_dict() for c in checks]}
    if not quiet:
        table = Table(title=f"{dataset}: ICP from the ground-truth pose (shift and fitness: medians)")
        for col in ("pairs", "n", "shift cm", "p90 cm", "deg", "fit GT", "fit ICP", "ICP better"):
            table.add_column(col)
        for kind, v in out["kinds"].items():
            s = v["summary"]
            if not s["pairs"]:
                table.add_row(kind, "0", *[""] * 6)
                continue
            table.add_row(
                kind,
                str(s["pairs"]),
                f"{s['shift_m_median'] * 100:.2f}",
                f"{s['shift_m_p90'] * 100:.2f}",
                f"{s['shift_deg_median']:.2f}",
                f"{s['fitness_gt_median']:.3f}",
                f"{s['fitness_icp_median']:.3f}",
                f"{s['icp_fits_better']} of {s['pairs']}",
            )
        console.print(table)
    if json_out is not None:
        write_json(Path(json_out), json_safe(out))
    return out
