"""Robust pose-graph optimisation over fragments: odometry chains plus uncertain loop closures.

Nodes are fragments with poses ``T_world_frag``. Edges say "``T_a_b`` maps points of fragment b
into fragment a" with a 6×6 information matrix in **Open3D's convention** (what
``get_information_matrix_from_point_clouds(pcd_b, pcd_a, d, T_a_b)`` returns): parameters ordered
(rotation ω, translation t), a small motion acting on the left, in frame a, so that the points p
of b seen in a move by ``ω × p + t``. With that convention ``eᵀ Ω e / (trace(Ω_tt)/3)`` is the
mean squared displacement of the overlap's points (m²) caused by the error e, which is what the
robust kernel thresholds: a loop is an outlier when it would move the surfaces it aligned by more
than ``robust_scale_m`` on average.

Two solvers:

* ``backend="gnc"`` (default): our own sparse Levenberg–Marquardt on SE(3) (local right
  perturbations, analytic Jacobians, a block-sparse normal matrix factorised by SuperLU), wrapped
  in graduated non-convexity with the Geman–McClure kernel on the loop edges (Yang et al., "GNC
  for spatial perception", 2020): it starts from the convex least-squares problem, where wrong
  loops cannot create local minima, and sharpens the kernel step by step so wrong loops lose
  their weight. Loops whose final residual stays under ``robust_scale_m`` are accepted and the
  graph is solved once more with exactly those loops at full weight, so the result does not
  depend on residual weights: adding wrong loops that get rejected changes nothing.
* ``backend="open3d"``: Open3D's ``global_optimization`` with line-process pruning, run per
  component (its Hessian is dense, so it grows like N²).

Odometry edges (consecutive fragments of one edge) and loops added with ``certain=True`` are
never down-weighted. The graph may hold several disconnected components (edges not joined yet);
each gets one fixed reference node. Loops between different odometry chains ("bridges") are only
used when at least ``min_bridge_loops`` of them, between distinct pairs of nodes, agree on how
the chains sit relative to each other: a single loop between two chains fits exactly whatever it
says, so nothing could ever reject it. When chains are bridged, a chain without fixed nodes is
first moved rigidly by the agreed alignment, so chains may start in unrelated frames (e.g. each
edge in its own).
"""

from __future__ import annotations

import time
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import open3d as o3d
import scipy.sparse as sp
from pydantic import BaseModel, ConfigDict, Field
from scipy.sparse.linalg import splu

_reg = o3d.pipelines.registration


class PoseGraphError(ValueError):
    """Bad input to the pose graph (unknown node, non-rigid transform, bad information matrix)."""


class PoseGraphParams(BaseModel):
    """Settings of the pose-graph optimiser (``cloud.posegraph``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # a misspelt option is an error

    backend: Literal["gnc", "open3d"] = Field(
        "gnc",
        description="solver: gnc (robust Levenberg–Marquardt, graduated non-convexity) or open3d "
        "(Open3D's global_optimization)",
    )
    robust_scale_m: float = Field(
        0.05, gt=0, description="loops implying a larger mean surface displacement are outliers"
    )
    gnc_factor: float = Field(1.4, gt=1.0, description="how fast the GNC kernel sharpens per step")
    gnc_max_steps: int = Field(40, ge=1, description="most GNC steps (kernel sharpenings) per optimisation")
    inner_iterations: int = Field(1, ge=1, description="LM iterations per GNC step")
    warmup_iterations: int = Field(5, ge=1, description="plain LM iterations before GNC starts")
    gnc_outlier_weight: float = Field(
        1e-3, gt=0, lt=0.5, description="GNC may stop early once every outlier weighs less"
    )
    max_iterations: int = Field(50, ge=1, description="LM iterations of a plain (non-robust) solve")
    relative_tolerance: float = Field(1e-7, gt=0, description="stop when the cost falls by less")
    min_bridge_loops: int = Field(2, ge=1, description="agreeing loops needed to join two chains")
    bridge_agree_m: float = Field(0.3, gt=0, description="bridge proposals this close agree")
    bridge_agree_deg: float = Field(10.0, gt=0, description="bridge proposals within this many degrees agree")
    open3d_max_correspondence_distance_m: float = Field(
        0.05,
        gt=0,
        description="open3d backend: correspondence distance in metres for its line-process weights",
    )
    open3d_edge_prune_threshold: float = Field(
        0.25,
        gt=0,
        lt=1,
        description="open3d backend: loops whose line-process weight falls below this are pruned",
    )
    open3d_preference_loop_closure: float = Field(
        1.0,
        gt=0,
        description="open3d backend: trust in loop closures against odometry (higher: loops count more)",
    )


@dataclass
class PoseGraphEdge:
    """One constraint: ``T_a_b`` maps points of node b into node a."""

    key_a: Hashable
    key_b: Hashable
    T_a_b: np.ndarray
    information: np.ndarray
    certain: bool
    is_loop: bool


@dataclass
class OptimiseResult:
    """Optimised poses and the verdict on every uncertain loop (by the id ``add_loop`` returned)."""

    poses: dict[Hashable, np.ndarray]  # T_world_frag per node
    accepted_loops: list[int]
    rejected_loops: list[int]
    seconds: float
    iterations: int  # LM iterations (gnc) / 1 per component (open3d)
    loop_weights: dict[int, float] = field(default_factory=dict)  # final GNC weight, 0..1
    loop_residual_m: dict[int, float] = field(default_factory=dict)  # RMS surface displacement
    rejected_reasons: dict[int, str] = field(default_factory=dict)
    components: list[list[Hashable]] = field(default_factory=list)
    reference_nodes: list[Hashable] = field(default_factory=list)
    initial_cost: float = 0.0
    final_cost: float = 0.0


# ---------------------------------------------------------------------------------- SE(3) helpers
def _skew(v: np.ndarray) -> np.ndarray:
    """(n,3) -> (n,3,3) cross-product matrices."""
    S = np.zeros((*v.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: (n,3) rotation vectors -> (n,3,3) rotation matrices."""
    th = np.linalg.norm(w, axis=-1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    W = _skew(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """(n,3,3) rotation matrices -> (n,3) rotation vectors (robust near 0 and π)."""
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sin(th)
    small = th < 1e-6
    scale = np.where(small, 0.5 + th**2 / 12.0, th / (2.0 * np.where(small, 1.0, s)))
    w = v * scale[..., None]
    near_pi = th > np.pi - 1e-3
    if np.any(near_pi):
        # sin θ → 0 loses the axis; take it from the largest diagonal of (R + I)/2 = a aᵀ.
        Rp = R[near_pi]
        # The symmetric part of (R + I)/2 is cos²(θ/2)·I + sin²(θ/2)·a aᵀ: the skew part
        # (sin θ · [a]×) would bias the axis.
        B = (Rp + np.transpose(Rp, (0, 2, 1))) / 4.0 + np.eye(3) / 2.0
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(k)), :, k]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.sign(np.sum(axis * v[near_pi], axis=-1))
        sign[sign == 0] = 1.0
        w[near_pi] = axis * (sign * th[near_pi])[:, None]
    return w


def _jl_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian of SO(3): d log(exp(δ) R) / dδ at R = exp(φ)."""
    th = np.linalg.norm(phi, axis=-1)
    small = th < 1e-5
    ths = np.where(small, 1.0, th)
    half = ths / 2.0
    coef = np.where(small, 1.0 / 12.0, (1.0 - half / np.tan(half)) / ths**2)
    W = _skew(phi)
    return np.eye(3) - 0.5 * W + coef[..., None, None] * (W @ W)


def _as_rigid(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise PoseGraphError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if float(np.abs(R @ R.T - np.eye(3)).max()) > 1e-5 or np.linalg.det(R) < 0.0:
        raise PoseGraphError(f"{name} is not a rigid transform (rotation part not orthonormal)")
    if float(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max()) > 1e-9:
        raise PoseGraphError(f"{name} must have a last row of (0, 0, 0, 1), got {T[3]}")
    out = T.copy()
    # Re-orthonormalise so round-off from long chains does not accumulate in the optimiser.
    U, _, Vt = np.linalg.svd(R)
    out[:3, :3] = U @ Vt
    return out


def _check_information(info: np.ndarray, name: str) -> np.ndarray:
    info = np.asarray(info, dtype=np.float64)
    if info.shape != (6, 6) or not np.isfinite(info).all():
        raise PoseGraphError(f"{name} must be a finite 6x6 matrix, got shape {info.shape}")
    big = max(1.0, float(np.abs(info).max()))
    if float(np.abs(info - info.T).max()) > 1e-6 * big:
        raise PoseGraphError(f"{name} must be symmetric")
    ev = np.linalg.eigvalsh(info)
    if ev[0] < -1e-8 * max(1.0, ev[-1]) or np.trace(info[3:, 3:]) <= 0.0:
        raise PoseGraphError(
            f"{name} must be positive semi-definite with a positive translation block "
            f"(eigenvalues {ev[0]:.3g}..{ev[-1]:.3g})"
        )
    return (info + info.T) / 2.0


def information_from_points(points: np.ndarray) -> np.ndarray:
    """Open3D-convention information of an alignment supported by ``points`` (in frame a).

    ``Σ Gᵀ G`` with ``G = [-[p]×, I]``, exactly what ``get_information_matrix_from_point_clouds``
    sums over its correspondences; useful where no point clouds are at hand (tests, defaults).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise PoseGraphError(f"points must have shape (N>0, 3), got {p.shape}")
    S = _skew(p)
    info = np.zeros((6, 6))
    info[:3, :3] = np.einsum("nji,njk->ik", S, S)  # Σ [p]×ᵀ[p]×
    info[:3, 3:] = S.sum(0)  # Σ (-[p]×)ᵀ = Σ [p]×
    info[3:, :3] = -S.sum(0)
    info[3:, 3:] = len(p) * np.eye(3)
    return info


def information_in_frame(information: np.ndarray, T_w_a: np.ndarray) -> np.ndarray:
    """An Open3D-convention information matrix about frame w's origin, re-expressed about frame a.

    ``Adᵀ Ω Ad`` with ``Ad = [[R, 0], [[t]× R, R]]`` of ``T_w_a`` in the (ω, t) order: a twist in
    w is ``Ad`` times the same motion's twist in a. A constraint from node a needs its
    information in a's frame (what ``information_from_points`` gives for points in a), but a
    registration against the world map measures it about the world origin.
    """
    T = _as_rigid(T_w_a, "T_w_a")
    info = _check_information(information, "information")
    R, t = T[:3, :3], T[:3, 3]
    ad = np.zeros((6, 6))
    ad[:3, :3] = R
    ad[3:, :3] = _skew(t) @ R
    ad[3:, 3:] = R
    out = ad.T @ info @ ad
    return (out + out.T) / 2.0


def isotropic_information(n_points: float = 1000.0, radius_m: float = 1.0) -> np.ndarray:
    """Expected Open3D information of ``n_points`` spread evenly on a sphere of ``radius_m``.

    The default for odometry edges, whose accuracy the edge does not report.
    """
    if not (n_points > 0 and radius_m > 0):
        raise PoseGraphError(f"n_points and radius_m must be positive, got {n_points}, {radius_m}")
    return np.diag([2.0 * radius_m**2 / 3.0] * 3 + [1.0] * 3) * float(n_points)


# ---------------------------------------------------------------------------------- the graph
class PoseGraph:
    """Fragments (nodes) and constraints between them; :meth:`optimise` solves it robustly."""

    def __init__(self) -> None:
        self._keys: list[Hashable] = []
        self._index: dict[Hashable, int] = {}
        self._poses: list[np.ndarray] = []
        self._fixed: list[bool] = []
        self.odometry: list[PoseGraphEdge] = []
        self.loops: dict[int, PoseGraphEdge] = {}
        self._next_loop = 0

    # -- building --------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._keys)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._index

    @property
    def keys(self) -> list[Hashable]:
        return list(self._keys)

    def pose(self, key: Hashable) -> np.ndarray:
        """Current estimate of ``T_world_frag`` (after :meth:`optimise` with ``apply=True``)."""
        return self._poses[self._node(key)].copy()

    def set_pose(self, key: Hashable, T_world_frag: np.ndarray) -> None:
        """Replace a node's initial guess (e.g. after an edge's map was placed in the world)."""
        self._poses[self._node(key)] = _as_rigid(T_world_frag, f"T_world_frag of {key!r}")

    def add_node(self, key: Hashable, T_world_frag: np.ndarray, fixed: bool = False) -> None:
        """Add a fragment with its initial pose; ``fixed`` pins it (its component's reference)."""
        if key in self._index:
            raise PoseGraphError(f"node {key!r} already exists")
        self._index[key] = len(self._keys)
        self._keys.append(key)
        self._poses.append(_as_rigid(T_world_frag, f"T_world_frag of {key!r}"))
        self._fixed.append(bool(fixed))

    def add_odometry(
        self,
        key_a: Hashable,
        key_b: Hashable,
        T_a_b: np.ndarray | None = None,
        information: np.ndarray | None = None,
    ) -> None:
        """A certain edge between consecutive fragments of one edge.

        ``T_a_b`` defaults to the nodes' current relative pose (``inv(T_edge_frag_a) @
        T_edge_frag_b`` when the poses came from the edge's chain); ``information`` to
        :func:`isotropic_information`.
        """
        ia, ib = self._node(key_a), self._node(key_b)
        if ia == ib:
            raise PoseGraphError(f"odometry edge from {key_a!r} to itself")
        T = np.linalg.inv(self._poses[ia]) @ self._poses[ib] if T_a_b is None else T_a_b
        info = isotropic_information() if information is None else information
        self.odometry.append(
            PoseGraphEdge(
                key_a,
                key_b,
                _as_rigid(T, "odometry T_a_b"),
                _check_information(info, "odometry information"),
                certain=True,
                is_loop=False,
            )
        )

    def add_loop(
        self,
        key_a: Hashable,
        key_b: Hashable,
        T_a_b: np.ndarray,
        information: np.ndarray,
        certain: bool = False,
    ) -> int:
        """A loop closure (intra- or inter-edge); returns its id for the optimiser's verdicts."""
        ia, ib = self._node(key_a), self._node(key_b)
        if ia == ib:
            raise PoseGraphError(f"loop edge from {key_a!r} to itself")
        lid = self._next_loop
        self._next_loop += 1
        self.loops[lid] = PoseGraphEdge(
            key_a,
            key_b,
            _as_rigid(T_a_b, "loop T_a_b"),
            _check_information(information, "loop information"),
            certain=bool(certain),
            is_loop=True,
        )
        return lid

    def remove_loop(self, loop_id: int) -> None:
        """Forget a loop (e.g. one rejected so often that it is not worth re-testing)."""
        if loop_id not in self.loops:
            raise PoseGraphError(f"no loop with id {loop_id}")
        del self.loops[loop_id]

    def _node(self, key: Hashable) -> int:
        try:
            return self._index[key]
        except (KeyError, TypeError):
            raise PoseGraphError(f"unknown node {key!r}") from None

    # -- solving ---------------------------------------------------------------------------
    def optimise(self, params: PoseGraphParams | None = None, apply: bool = True) -> OptimiseResult:
        """Optimise all poses; with ``apply`` the result becomes the next call's initial guess."""
        p = params or PoseGraphParams()
        t0 = time.perf_counter()
        n = len(self._keys)
        poses = np.stack(self._poses) if n else np.zeros((0, 4, 4))
        loop_ids = sorted(self.loops)
        plan = self._plan(poses, loop_ids, p)
        poses = plan.poses
        if p.backend == "gnc":
            solved = _solve_gnc(poses, plan.fixed, plan.edges, plan.robust, p)
        else:
            solved = _solve_open3d(poses, plan, p)
        result = OptimiseResult(
            poses={k: solved.poses[i].copy() for i, k in enumerate(self._keys)},
            accepted_loops=[],
            rejected_loops=[],
            seconds=0.0,
            iterations=solved.iterations,
            components=[[self._keys[i] for i in comp] for comp in plan.components],
            reference_nodes=[self._keys[i] for i in plan.references],
            initial_cost=solved.initial_cost,
            final_cost=solved.final_cost,
        )
        for lid in loop_ids:
            if lid in plan.dropped:
                result.rejected_loops.append(lid)
                result.rejected_reasons[lid] = plan.dropped[lid]
                result.loop_weights[lid] = 0.0
                continue
            j = plan.edge_of_loop[lid]
            w, r = float(solved.weights[j]), float(solved.residual_m[j])
            result.loop_weights[lid], result.loop_residual_m[lid] = w, r
            if solved.accepted[j]:
                result.accepted_loops.append(lid)
            else:
                result.rejected_loops.append(lid)
                result.rejected_reasons[lid] = (
                    f"residual {r * 1e3:.0f} mm exceeds robust scale {p.robust_scale_m * 1e3:.0f} mm"
                    if p.backend == "gnc"
                    else "pruned by Open3D's line process"
                )
        if apply:
            self._poses = [solved.poses[i].copy() for i in range(n)]
        result.seconds = time.perf_counter() - t0
        return result

    def _plan(self, poses: np.ndarray, loop_ids: list[int], p: PoseGraphParams) -> _Plan:
        """Chains, bridges between them, components, reference nodes and the edge arrays."""
        n = len(self._keys)
        poses = poses.copy()
        chain = _UnionFind(n)
        for e in self.odometry:
            chain.union(self._index[e.key_a], self._index[e.key_b])
        for lid in loop_ids:
            e = self.loops[lid]
            if e.certain:
                chain.union(self._index[e.key_a], self._index[e.key_b])
        chain_of = np.array([chain.find(i) for i in range(n)], dtype=np.int64)
        fixed = np.array(self._fixed, dtype=bool)
        chain_fixed = {int(c) for c in chain_of[fixed]}

        # Group uncertain loops between different chains by chain pair, find agreeing sets.
        dropped: dict[int, str] = {}
        # Per pair (ca < cb): (loop id, proposed T_ca_cb, position of the loop's cb-side node).
        bridges: dict[tuple[int, int], list[tuple[int, np.ndarray, np.ndarray]]] = {}
        for lid in loop_ids:
            e = self.loops[lid]
            if e.certain:
                continue
            ia, ib = self._index[e.key_a], self._index[e.key_b]
            ca, cb = int(chain_of[ia]), int(chain_of[ib])
            if ca == cb:
                continue
            # Proposal: the transform moving chain cb's frame into chain ca's frame.
            T_ca_cb = poses[ia] @ e.T_a_b @ np.linalg.inv(poses[ib])
            if ca < cb:
                bridges.setdefault((ca, cb), []).append((lid, T_ca_cb, poses[ib][:3, 3]))
            else:
                bridges.setdefault((cb, ca), []).append((lid, np.linalg.inv(T_ca_cb), poses[ia][:3, 3]))
        support: list[tuple[int, int, int, np.ndarray]] = []
        for (ca, cb), props in bridges.items():
            best_T = np.eye(4)
            best_key = (0, 0)
            for _, T, _ in props:
                # Two proposals agree when they put the loops' nodes at nearly the same place
                # and turn them alike (independent of where the chain's origin lies).
                agree = [
                    lid2
                    for lid2, T2, x2 in props
                    if np.linalg.norm((T2[:3, :3] - T[:3, :3]) @ x2 + T2[:3, 3] - T[:3, 3])
                    <= p.bridge_agree_m
                    and _angle_deg(T2[:3, :3] @ T[:3, :3].T) <= p.bridge_agree_deg
                ]
                # Loops agree as independent evidence only between different pairs of nodes: the
                # same loop twice (or two measurements of one pair) is one vote. The set with the
                # most votes wins (copies of one wrong loop must not outrank distinct good ones).
                key = (_votes(self.loops, agree), len(agree))
                if key > best_key:
                    best_T, best_key = T, key
            votes = best_key[0]
            if votes >= p.min_bridge_loops:
                support.append((votes, ca, cb, best_T))
            else:
                for lid, _, _ in props:
                    dropped[lid] = (
                        f"bridges two chains with only {votes} agreeing loop(s) between distinct fragments "
                        f"(min_bridge_loops={p.min_bridge_loops})"
                    )
        # Join chains greedily, best-supported bridge first (a maximum spanning forest); a
        # component without fixed nodes is moved rigidly into its partner's frame. ``moved[c]``
        # is what chain c's poses have been multiplied by so far, so later proposals (made in
        # the chains' original frames) are re-expressed in the current ones.
        support.sort(key=lambda s: -s[0])
        chains = sorted(set(chain_of.tolist()))
        comp = _UnionFind(n)
        comp_fixed = {c: (c in chain_fixed) for c in chains}
        moved = {c: np.eye(4) for c in chains}
        for _, ca, cb, T_ca_cb in support:
            ra, rb = comp.find(ca), comp.find(cb)
            if ra == rb:
                continue
            fa, fb = comp_fixed[ra], comp_fixed[rb]
            T_now = moved[ca] @ T_ca_cb @ np.linalg.inv(moved[cb])  # comp rb's frame -> comp ra's
            if not fb:
                X, target = T_now, rb
            elif not fa:
                X, target = np.linalg.inv(T_now), ra
            else:  # both pinned: each keeps its frame, the loops pull on the free nodes
                X, target = None, -1
            if X is not None:
                for c in chains:
                    if comp.find(c) == target:
                        sel = chain_of == c
                        poses[sel] = X @ poses[sel]
                        moved[c] = X @ moved[c]
            root = comp.union(ra, rb)
            comp_fixed[root] = fa or fb
        for (ca, cb), props in bridges.items():
            if comp.find(ca) != comp.find(cb):
                for lid, _, _ in props:
                    dropped.setdefault(lid, "bridges two chains that were not joined")
        comp_of = np.array([comp.find(int(c)) for c in chain_of], dtype=np.int64)
        components: list[list[int]] = []
        references: list[int] = []
        solve_fixed = fixed.copy()
        for root in dict.fromkeys(comp_of.tolist()):
            members = [int(i) for i in np.flatnonzero(comp_of == root)]
            components.append(members)
            pinned = [i for i in members if fixed[i]]
            ref = pinned[0] if pinned else members[0]
            references.append(ref)
            solve_fixed[ref] = True

        edges: list[PoseGraphEdge] = list(self.odometry)
        robust = [False] * len(edges)
        edge_of_loop: dict[int, int] = {}
        for lid in loop_ids:
            if lid in dropped:
                continue
            edge_of_loop[lid] = len(edges)
            edges.append(self.loops[lid])
            robust.append(not self.loops[lid].certain)
        arr = _EdgeArrays.build(edges, self._index)
        return _Plan(
            poses=poses,
            fixed=solve_fixed,
            edges=arr,
            robust=np.asarray(robust, dtype=bool),
            edge_of_loop=edge_of_loop,
            dropped=dropped,
            components=components,
            references=references,
        )


# ---------------------------------------------------------------------------------- internals
def _votes(loops: Mapping[int, PoseGraphEdge], ids: Sequence[int]) -> int:
    """Distinct node pairs among the loops ``ids``."""
    return len({frozenset((loops[i].key_a, loops[i].key_b)) for i in ids})


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, a: int, b: int) -> int:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            # The smaller index stays root, so components keep the order nodes were added in.
            ra, rb = min(ra, rb), max(ra, rb)
            self.parent[rb] = ra
        return ra


@dataclass
class _EdgeArrays:
    a: np.ndarray  # (m,) node index of a
    b: np.ndarray  # (m,) node index of b
    R_z: np.ndarray  # (m,3,3) measured rotation of T_a_b
    t_z: np.ndarray  # (m,3)
    info: np.ndarray  # (m,6,6)
    scale: np.ndarray  # (m,) trace(Ω_tt)/3: turns eᵀΩe into a mean squared displacement

    @classmethod
    def build(cls, edges: Iterable[PoseGraphEdge], index: dict[Hashable, int]) -> _EdgeArrays:
        edges = list(edges)
        m = len(edges)
        if m == 0:
            return cls(
                np.zeros(0, np.int64),
                np.zeros(0, np.int64),
                np.zeros((0, 3, 3)),
                np.zeros((0, 3)),
                np.zeros((0, 6, 6)),
                np.zeros(0),
            )
        T = np.stack([e.T_a_b for e in edges])
        info = np.stack([e.information for e in edges])
        return cls(
            np.array([index[e.key_a] for e in edges], np.int64),
            np.array([index[e.key_b] for e in edges], np.int64),
            T[:, :3, :3].copy(),
            T[:, :3, 3].copy(),
            info,
            np.trace(info[:, 3:, 3:], axis1=1, axis2=2) / 3.0,
        )


@dataclass
class _Plan:
    poses: np.ndarray
    fixed: np.ndarray
    edges: _EdgeArrays
    robust: np.ndarray
    edge_of_loop: dict[int, int]
    dropped: dict[int, str]
    components: list[list[int]]
    references: list[int]


@dataclass
class _Solved:
    poses: np.ndarray
    weights: np.ndarray  # per edge of the plan
    residual_m: np.ndarray
    accepted: np.ndarray
    iterations: int
    initial_cost: float
    final_cost: float


def _residuals(R: np.ndarray, t: np.ndarray, E: _EdgeArrays) -> tuple[np.ndarray, ...]:
    """Errors e = (log R_E, t_E) of E = X_a⁻¹ X_b Z⁻¹, plus R_y, t_y of Y = X_a⁻¹ X_b."""
    Ra, Rb = R[E.a], R[E.b]
    RaT = np.transpose(Ra, (0, 2, 1))
    R_y = RaT @ Rb
    t_y = np.einsum("nij,nj->ni", RaT, t[E.b] - t[E.a])
    R_e = R_y @ np.transpose(E.R_z, (0, 2, 1))
    t_e = t_y - np.einsum("nij,nj->ni", R_e, E.t_z)
    e = np.concatenate([so3_log(R_e), t_e], axis=1)
    return e, R_y, t_y


def _chi2(e: np.ndarray, E: _EdgeArrays) -> np.ndarray:
    return np.einsum("ni,nij,nj->n", e, E.info, e)


def _cost(R: np.ndarray, t: np.ndarray, E: _EdgeArrays, w: np.ndarray) -> float:
    e, _, _ = _residuals(R, t, E)
    return float(np.sum(w * _chi2(e, E)))


class _System:
    """The normal equations' sparsity, fixed for one solve: assembled by ``bincount``, not COO.

    The 6×6 blocks of each edge land at precomputed positions of the CSC data array, and the
    variables are renumbered once by a minimum-degree ordering, so SuperLU neither sums
    duplicates nor re-orders on every iteration (together about half of an iteration's time).
    """

    def __init__(self, E: _EdgeArrays, fixed: np.ndarray) -> None:
        free = np.flatnonzero(~fixed)
        self.free = free
        self.n_var = len(free)
        var_of = np.full(len(fixed), -1, np.int64)
        var_of[free] = np.arange(self.n_var)
        self.va, self.vb = var_of[E.a], var_of[E.b]
        N = self.n_var * 6
        ii, jj = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
        rows, cols, self._masks = [], [], []
        for vp, vq in ((self.va, self.va), (self.va, self.vb), (self.vb, self.va), (self.vb, self.vb)):
            ok = (vp >= 0) & (vq >= 0)
            self._masks.append(ok)
            rows.append((vp[ok, None, None] * 6 + ii).ravel())
            cols.append((vq[ok, None, None] * 6 + jj).ravel())
        # Every variable's diagonal is in the pattern, so damping has a slot even for a free
        # node that no edge touches.
        rows.append(np.arange(N))
        cols.append(np.arange(N))
        r, c = np.concatenate(rows), np.concatenate(cols)
        if N and len(r) > N:
            probe = sp.csc_matrix((np.ones(len(r)), (r, c)), shape=(N, N))
            # perm_c[i] is the position SuperLU's ordering gives original variable i.
            new_of_old = splu(probe + sp.identity(N, format="csc") * N, permc_spec="MMD_AT_PLUS_A").perm_c
        else:
            new_of_old = np.arange(N)
        self.new_of_old = new_of_old
        r, c = new_of_old[r], new_of_old[c]
        key = c * max(N, 1) + r  # CSC order: by column, then row
        uniq, self._slot = np.unique(key, return_inverse=True)
        self._rows = (uniq % max(N, 1)).astype(np.int32)
        col_of = uniq // max(N, 1)
        self._indptr = np.searchsorted(col_of, np.arange(N + 1)).astype(np.int32)
        self._n_entries = len(uniq)
        self._n_pairs = len(r) - N
        self._diag_slots = self._slot[len(r) - N :]
        self.N = N

    def assemble(self, blocks: list[np.ndarray], g_a: np.ndarray, g_b: np.ndarray) -> tuple[np.ndarray, ...]:
        """CSC data (without diagonal extras) and the gradient, in the solver's numbering."""
        vals = np.concatenate([blk[ok].ravel() for blk, ok in zip(blocks, self._masks, strict=True)])
        data = np.bincount(self._slot[: self._n_pairs], weights=vals, minlength=self._n_entries)
        g = np.zeros((self.n_var, 6))
        for vi, gi in ((self.va, g_a), (self.vb, g_b)):
            ok = vi >= 0
            np.add.at(g, vi[ok], gi[ok])
        gp = np.empty(self.N)
        gp[self.new_of_old] = g.ravel()
        return data, gp

    def solve(self, data: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
        """δ of (H + λ·diag(H) + ε) δ = -g, returned in node order (free nodes × 6)."""
        d = data.copy()
        diag = data[self._diag_slots]
        d[self._diag_slots] += lam * diag + 1e-9 * max(1.0, float(diag.max()))
        H = sp.csc_matrix((d, self._rows, self._indptr), shape=(self.N, self.N))
        x = splu(H, permc_spec="NATURAL", options={"SymmetricMode": True}).solve(-g)
        return x[self.new_of_old].reshape(-1, 6)


def _linearise(
    R: np.ndarray, t: np.ndarray, E: _EdgeArrays, w: np.ndarray
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, float]:
    """Per-edge Gauss–Newton blocks over the two nodes' local perturbations (ω, v)."""
    e, R_y, t_y = _residuals(R, t, E)
    m = len(e)
    # de/dm for E' = M E (M a left-form small motion): [[Jl⁻¹(e_ω), 0], [-[t_E]×, I]].
    A = np.zeros((m, 6, 6))
    A[:, :3, :3] = _jl_inv(e[:, :3])
    A[:, 3:, :3] = -_skew(e[:, 3:])
    A[:, 3:, 3:] = np.eye(3)
    # dm/dδ_b = Ad(Y) in (ω, v) order: [[R_y, 0], [[t_y]× R_y, R_y]]; dm/dδ_a = -I.
    Ad = np.zeros((m, 6, 6))
    Ad[:, :3, :3] = R_y
    Ad[:, 3:, :3] = _skew(t_y) @ R_y
    Ad[:, 3:, 3:] = R_y
    # Ja = -A and Jb = A·Ad, so the blocks below are products of A, Ad and Ω only.
    Wi = E.info * w[:, None, None]
    AtW = np.transpose(A, (0, 2, 1)) @ Wi
    AtWA = AtW @ A
    AtWAJ = AtWA @ Ad
    H_aa = AtWA
    H_ab = -AtWAJ
    H_ba = np.transpose(H_ab, (0, 2, 1))
    H_bb = np.transpose(Ad, (0, 2, 1)) @ AtWAJ
    AtWe = np.einsum("nij,nj->ni", AtW, e)
    g_a = -AtWe
    g_b = np.einsum("nji,nj->ni", Ad, AtWe)
    return [H_aa, H_ab, H_ba, H_bb], g_a, g_b, float(np.sum(w * _chi2(e, E)))


def _retract(R: np.ndarray, t: np.ndarray, delta: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, ...]:
    """X ← X · (exp(ω), v) for the free nodes: R ← R exp(ω), t ← t + R v."""
    R2, t2 = R.copy(), t.copy()
    Rf = R[free]
    R2[free] = Rf @ so3_exp(delta[:, :3])
    t2[free] = t[free] + np.einsum("nij,nj->ni", Rf, delta[:, 3:])
    return R2, t2


def _levenberg_marquardt(
    R: np.ndarray,
    t: np.ndarray,
    E: _EdgeArrays,
    w: np.ndarray,
    system: _System,
    iterations: int,
    rtol: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Minimise Σ wᵢ eᵢᵀΩᵢeᵢ; returns poses, iterations used and the last damping."""
    used = 0
    if system.n_var == 0 or len(E.a) == 0:
        return R, t, used, lam
    for _ in range(iterations):
        blocks, g_a, g_b, cost = _linearise(R, t, E, w)
        if cost <= 0.0:
            break
        data, g = system.assemble(blocks, g_a, g_b)
        used += 1
        improved = False
        cost2 = cost
        for _attempt in range(4):
            try:
                delta = system.solve(data, g, lam)
            except RuntimeError:  # singular even with damping
                lam = max(lam * 100.0, 1e-6)
                continue
            # Backtrack along the (descent) direction before damping harder: a residual
            # evaluation costs a tenth of a factorisation.
            step = 1.0
            for _half in range(5):
                R2, t2 = _retract(R, t, step * delta, system.free)
                cost2 = _cost(R2, t2, E, w)
                if cost2 <= cost:
                    break
                step *= 0.5
            if cost2 <= cost:
                R, t = R2, t2
                lam = max(lam / 5.0, 1e-9) if step == 1.0 else lam
                improved = True
                break
            lam = max(lam * 100.0, 1e-6)
        if not improved or cost - cost2 <= rtol * max(cost, 1e-300) or float(np.abs(delta).max()) < 1e-10:
            break
    return R, t, used, lam


def _solve_gnc(
    poses: np.ndarray, fixed: np.ndarray, E: _EdgeArrays, robust: np.ndarray, p: PoseGraphParams
) -> _Solved:
    R = poses[:, :3, :3].copy()
    t = poses[:, :3, 3].copy()
    m = len(E.a)
    w = np.ones(m)
    e0, _, _ = _residuals(R, t, E)
    initial_cost = float(np.sum(_chi2(e0, E)))
    system = _System(E, fixed)
    iters = 0
    lam = 1e-6
    c2 = p.robust_scale_m**2

    def rsq() -> np.ndarray:
        e, _, _ = _residuals(R, t, E)
        return np.maximum(_chi2(e, E), 0.0) / E.scale

    def lm(weights: np.ndarray, iterations: int) -> None:
        nonlocal R, t, iters, lam
        R, t, k, lam = _levenberg_marquardt(R, t, E, weights, system, iterations, p.relative_tolerance, lam)
        iters += k

    # Without uncertain loops this is the whole solve; with them it only has to bring the
    # odometry-consistent part close, so GNC starts from a sensible point (wrong loops make the
    # plain least-squares problem very non-linear, and converging it would be wasted work).
    lm(w, p.max_iterations if not np.any(robust) else p.warmup_iterations)
    r2 = rsq() if m else np.zeros(0)
    accepted = np.ones(m, bool)
    w_final = w
    if np.any(robust):
        mu = max(2.0 * float(r2[robust].max()) / c2, 1.0)
        previous: np.ndarray | None = None
        for _ in range(p.gnc_max_steps):
            w[robust] = (mu * c2 / (r2[robust] + mu * c2)) ** 2
            lm(w, p.inner_iterations)
            r2 = rsq()
            wr, inlier = w[robust], r2[robust] <= c2
            # Stop early once the verdicts are stable, agree with the weights, and the outliers
            # have lost their pull; otherwise sharpen until Geman–McClure at the robust scale.
            settled = (
                previous is not None
                and np.array_equal(previous, inlier)
                and np.array_equal(wr > 0.5, inlier)
                and (np.all(inlier) or float(wr[~inlier].max()) < p.gnc_outlier_weight)
            )
            previous = inlier
            if mu <= 1.0 or settled:
                break
            mu = max(mu / p.gnc_factor, 1.0)
        accepted = ~robust | (r2 <= c2)
        # Final solve with exactly the accepted loops at full weight: the optimum then does not
        # depend on how much weight the rejected ones kept.
        w_final = accepted.astype(np.float64)
        lm(w_final, p.max_iterations)
        r2 = rsq()
    out = np.tile(np.eye(4), (len(R), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    return _Solved(
        poses=out,
        weights=w.copy(),
        residual_m=np.sqrt(r2),
        accepted=accepted,
        iterations=iters,
        initial_cost=initial_cost,
        final_cost=_cost(R, t, E, w_final),
    )


def _solve_open3d(poses: np.ndarray, plan: _Plan, p: PoseGraphParams) -> _Solved:
    """Open3D's LM + line process, one pose graph per component (reference node fixed)."""
    E = plan.edges
    m = len(E.a)
    out = poses.copy()
    accepted = ~plan.robust.copy()
    weights = np.ones(m)
    initial_cost = 0.0
    if m:
        e0, _, _ = _residuals(poses[:, :3, :3], poses[:, :3, 3], E)
        initial_cost = float(np.sum(_chi2(e0, E)))
    for members, ref in zip(plan.components, plan.references, strict=True):
        local = {g: i for i, g in enumerate(members)}
        idx = [j for j in range(m) if int(E.a[j]) in local]
        if not idx:
            continue
        graph = _reg.PoseGraph()
        for g in members:
            graph.nodes.append(_reg.PoseGraphNode(out[g]))
        for j in idx:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = E.R_z[j], E.t_z[j]
            # Open3D: source = b, target = a, transformation = T_target_source.
            graph.edges.append(
                _reg.PoseGraphEdge(
                    local[int(E.b[j])], local[int(E.a[j])], T, E.info[j], uncertain=bool(plan.robust[j])
                )
            )
        option = _reg.GlobalOptimizationOption(
            max_correspondence_distance=p.open3d_max_correspondence_distance_m,
            edge_prune_threshold=p.open3d_edge_prune_threshold,
            preference_loop_closure=p.open3d_preference_loop_closure,
            reference_node=local[ref],
        )
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            _reg.global_optimization(
                graph,
                _reg.GlobalOptimizationLevenbergMarquardt(),
                _reg.GlobalOptimizationConvergenceCriteria(),
                option,
            )
        for i, g in enumerate(members):
            out[g] = np.asarray(graph.nodes[i].pose)
        # Pruning keeps the surviving edges in order: match them back with two pointers.
        kept = list(graph.edges)
        k = 0
        for j in idx:
            if (
                k < len(kept)
                and (kept[k].source_node_id, kept[k].target_node_id)
                == (
                    local[int(E.b[j])],
                    local[int(E.a[j])],
                )
                and np.allclose(np.asarray(kept[k].transformation)[:3, 3], E.t_z[j])
            ):
                accepted[j] = True
                k += 1
            else:
                weights[j] = 0.0
    R, t = out[:, :3, :3], out[:, :3, 3]
    r = np.zeros(m)
    final_cost = 0.0
    if m:
        e, _, _ = _residuals(R, t, E)
        chi = np.maximum(_chi2(e, E), 0.0)
        r = np.sqrt(chi / E.scale)
        final_cost = float(np.sum(chi[accepted]))
    return _Solved(out, weights, r, accepted, len(plan.components), initial_cost, final_cost)
