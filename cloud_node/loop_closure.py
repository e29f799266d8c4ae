"""Geometric verification of a loop-closure candidate between two fragments.

Place recognition only says two fragments *look* alike. Before a loop enters the pose graph it
must be shown to be a rigid alignment of their surfaces:

1. ORB descriptors of fragment b are matched to fragment a's (Hamming distance, Lowe's ratio test,
   mutual best matches), giving 3-D–3-D correspondences in the two fragment frames.
2. RANSAC over minimal sets of three correspondences (Kabsch/Umeyama without scale), run as one
   batch of hypotheses in numpy; samples whose pairwise distances differ between the fragments
   are discarded before fitting, since a rigid motion keeps them. The best hypothesis is refit
   on its inliers.
3. A KD-tree check that the feature estimate actually lays b's surface on a's (cheap; rejects
   most wrong candidates), then point-to-plane ICP between the fragments' surfaces (zero-crossing
   points of their TSDFs), coarse then fine, seeded by RANSAC; the refined transform must stay
   near the feature estimate.
4. The information matrix is Open3D's (``get_information_matrix_from_point_clouds``), the
   convention :mod:`cloud_node.posegraph` expects. A second, point-to-plane information over the
   same correspondences, expressed about their centroid with rotations scaled by their spread,
   tests for degeneracy: an alignment of a single plane (or two parallel ones) leaves motions
   along the plane unconstrained, its smallest eigenvalue collapses relative to the largest and
   the candidate is rejected, whatever its fitness.

Every rejection names its reason, so the cloud's logs say why a loop did not close.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from cloud_node import kernels
from edge_node.blocks import BlockSet, QuantisedBlocks, dequantise
from edge_node.fusion import CPU, grid_point_cloud, make_voxel_block_grid, open3d_weight_threshold
from proto import Fragment

_reg = o3d.pipelines.registration


class LoopClosureError(ValueError):
    """Bad input to loop verification (keypoint arrays of the wrong shape or dtype)."""


class LoopParams(BaseModel):
    """Settings of loop-closure verification (``cloud.loop_closure``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # a misspelt option is an error

    ratio: float = Field(0.8, gt=0, le=1, description="Lowe's ratio test on Hamming distances")
    mutual: bool = Field(True, description="keep only mutual best matches")
    max_hamming: int = Field(
        80, ge=1, le=256, description="largest Hamming distance (bits) of a descriptor match"
    )
    ransac_hypotheses: int = Field(
        2000, ge=10, description="rigid-motion hypotheses RANSAC draws from the descriptor matches"
    )
    ransac_refits: int = Field(
        2, ge=0, description="times the best RANSAC hypothesis is refit on its inliers"
    )
    inlier_distance_m: float = Field(0.05, gt=0, description="RANSAC inlier threshold")
    min_inliers: int = Field(
        12, ge=3, description="fewest RANSAC inliers to accept (also fewest keypoints and descriptor matches)"
    )
    min_inlier_ratio: float = Field(0.1, ge=0, le=1, description="of the descriptor matches")
    icp_coarse_voxel_m: float = Field(0.04, gt=0, description="surface downsampling, coarse ICP")
    icp_voxel_m: float = Field(0.02, gt=0, description="surface downsampling, fine ICP")
    icp_distance_m: float = Field(0.06, gt=0, description="coarse ICP correspondence distance")
    icp_fine_distance_m: float = Field(
        0.02, gt=0, description="fine ICP correspondence distance in metres (also for the information matrix)"
    )
    icp_iterations: int = Field(20, ge=1, description="per level")
    min_precheck_overlap: float = Field(
        0.25, ge=0, le=1, description="b's coarse points near a under the feature estimate, before ICP"
    )
    min_fitness: float = Field(0.3, ge=0, le=1, description="ICP inlier fraction of fragment b")
    max_rmse_m: float = Field(
        0.015, gt=0, description="largest fine ICP inlier RMSE in metres to accept a loop"
    )
    max_icp_shift_m: float = Field(0.15, gt=0, description="ICP may move the feature estimate this far")
    max_icp_shift_deg: float = Field(
        8.0, gt=0, description="ICP may turn the feature estimate this many degrees"
    )
    min_eigen_ratio: float = Field(0.02, gt=0, lt=1, description="degeneracy: λ_min/λ_max floor")
    min_surface_points: int = Field(
        200, ge=10, description="fewest downsampled surface points each fragment needs for ICP"
    )
    seed: int = Field(0, description="random seed of the feature RANSAC, for repeatable results")


@dataclass
class FragmentKeypoints:
    """A fragment's keypoints: 3-D positions in the fragment frame and their ORB descriptors."""

    xyz: np.ndarray  # (K,3) float64, metres, fragment frame
    descriptors: np.ndarray  # (K,32) uint8

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz, dtype=np.float64)
        d = np.asarray(self.descriptors)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise LoopClosureError(f"keypoint xyz must have shape (K, 3), got {xyz.shape}")
        if d.dtype != np.uint8 or d.shape != (len(xyz), 32):
            raise LoopClosureError(
                f"descriptors must be ({len(xyz)}, 32) uint8 to match xyz, got {d.shape} {d.dtype}"
            )
        if not np.isfinite(xyz).all():
            raise LoopClosureError("keypoint xyz contains non-finite values")
        self.xyz = xyz
        self.descriptors = np.ascontiguousarray(d)

    @classmethod
    def from_fragment(cls, frag: Fragment) -> FragmentKeypoints:
        return cls(np.asarray(frag.keypoints_xyz, np.float64), np.asarray(frag.descriptors, np.uint8))

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass
class LoopResult:
    """Verdict on one candidate; ``T_a_b`` maps points of fragment b into fragment a."""

    success: bool
    T_a_b: np.ndarray
    information: np.ndarray  # 6x6, Open3D convention (see cloud_node.posegraph)
    fitness: float  # ICP inlier fraction of b's surface points
    inlier_rmse_m: float
    n_inliers: int  # RANSAC inliers among the descriptor matches
    reason: str
    n_matches: int = 0
    eigen_ratio: float = 0.0  # normalised point-to-plane information, λ_min / λ_max
    seconds: float = 0.0


def fragment_point_cloud(
    fragment: Fragment | BlockSet, weight_threshold: float = 1.0
) -> o3d.geometry.PointCloud:
    """Zero-crossing surface points (with normals) of a fragment's TSDF, in the fragment frame.

    Built once per fragment and kept by the caller: loop verification reuses it for every
    candidate the fragment takes part in. With the compiled kernels, by
    :func:`cloud_node.kernels.surface_points` (the points Open3D's grid extraction gives, in
    half its time, and without holding the interpreter lock, which Open3D's holds: the cloud's
    slow path builds these beside the fast path's fusion); else through an Open3D grid.
    """
    if isinstance(fragment, Fragment):
        q = QuantisedBlocks(fragment.block_keys, fragment.tsdf_q, fragment.weight_q, fragment.color_q)
        blocks = dequantise(q, fragment.voxel_size_m, fragment.block_resolution, fragment.sdf_trunc_m)
    elif isinstance(fragment, BlockSet):
        blocks = fragment
    else:
        raise LoopClosureError(f"expected a Fragment or BlockSet, got {type(fragment).__name__}")
    if len(blocks) == 0:
        return o3d.geometry.PointCloud()
    if kernels.usable():  # the same points, without holding the interpreter lock (see kernels)
        ok, P, N, C = kernels.surface_points(
            np.ascontiguousarray(blocks.keys, np.int32),
            np.ascontiguousarray(blocks.tsdf, np.float32),
            np.ascontiguousarray(blocks.weight, np.float32),
            np.ascontiguousarray(blocks.color, np.float32),
            open3d_weight_threshold(weight_threshold),
        )
        if ok:
            pcd = o3d.geometry.PointCloud()
            pcd.points = o3d.utility.Vector3dVector((P * np.float32(blocks.voxel_size_m)).astype(np.float64))
            pcd.normals = o3d.utility.Vector3dVector(N.astype(np.float64))
            pcd.colors = o3d.utility.Vector3dVector(C.astype(np.float64))
            return pcd
    # The blocks go into a grid as they are (same frame, same lattice): no resampling.
    vbg = make_voxel_block_grid(blocks.voxel_size_m, blocks.block_resolution, len(blocks))
    buf_t, _ = vbg.hashmap().activate(o3d.core.Tensor(blocks.keys.astype(np.int32), device=CPU))
    buf = buf_t.numpy().astype(np.int64)
    # Views are taken after activation, which may reallocate the buffers.
    vbg.attribute("tsdf").numpy()[buf] = blocks.tsdf[..., None]
    vbg.attribute("weight").numpy()[buf] = blocks.weight[..., None]
    vbg.attribute("color").numpy()[buf] = blocks.color
    return grid_point_cloud(vbg, weight_threshold)


# ---------------------------------------------------------------------------------- matching
def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8, mutual: bool = True, max_hamming: int = 80
) -> np.ndarray:
    """(M,2) index pairs (i_a, i_b) of good ORB matches between two descriptor sets."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
    pairs = []
    best_a_of_b: dict[int, int] = {}
    for m in bf.knnMatch(desc_b, desc_a, k=2):
        if len(m) < 2:
            continue
        best, second = m
        if best.distance <= max_hamming and best.distance < ratio * second.distance:
            best_a_of_b[best.queryIdx] = best.trainIdx
    if not best_a_of_b:
        return np.zeros((0, 2), np.int64)
    if mutual:
        back = {m.queryIdx: m.trainIdx for m in bf.match(desc_a, desc_b)}
        pairs = [(ia, ib) for ib, ia in best_a_of_b.items() if back.get(ia) == ib]
    else:
        pairs = [(ia, ib) for ib, ia in best_a_of_b.items()]
    return np.asarray(pairs, np.int64).reshape(-1, 2)


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid ``T`` (4x4) minimising Σ w |T·src − dst|²; batched over a leading axis if 3-D input."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    single = src.ndim == 2
    if single:
        src, dst = src[None], dst[None]
        weights = None if weights is None else np.asarray(weights, np.float64)[None]
    w = np.ones(src.shape[:2]) if weights is None else weights
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    cs = np.einsum("bn,bnk->bk", w, src)
    cd = np.einsum("bn,bnk->bk", w, dst)
    S = np.einsum("bn,bni,bnj->bij", w, src - cs[:, None], dst - cd[:, None])
    U, _, Vt = np.linalg.svd(S)
    d = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    d[d == 0] = 1.0
    D = np.tile(np.eye(3), (len(S), 1, 1))
    D[:, 2, 2] = d
    R = np.transpose(Vt, (0, 2, 1)) @ D @ np.transpose(U, (0, 2, 1))
    T = np.tile(np.eye(4), (len(S), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cd - np.einsum("bij,bj->bi", R, cs)
    return T[0] if single else T


def _residuals_sq(T: np.ndarray, pts_b: np.ndarray, pts_a: np.ndarray) -> np.ndarray:
    """(h,M) squared distances |R_h·b_m + t_h − a_m|² for h rigid hypotheses, as one GEMM.

    Why: moving every point under every hypothesis materialises an (h,M,3) array; with 2000
    hypotheses and a few hundred matches that took 0.4 s per loop candidate (einsum) and was
    most of the cloud's time under load. Expanded, the distance is
    |b|² + |a|² + |t|² + 2(Rᵀt)·b − 2t·a − 2 vec(R)·vec(a bᵀ): one (h,15)×(15,M) product.
    """
    R, t = T[:, :3, :3], T[:, :3, 3]
    a = np.asarray(pts_a, np.float64)
    b = np.asarray(pts_b, np.float64)
    coef = np.concatenate(
        [2.0 * np.einsum("hji,hj->hi", R, t), -2.0 * t, -2.0 * R.reshape(len(T), 9)], axis=1
    )
    feats = np.concatenate([b, a, (a[:, :, None] * b[:, None, :]).reshape(len(a), 9)], axis=1)
    err2 = coef @ feats.T
    err2 += (np.sum(a * a, axis=1) + np.sum(b * b, axis=1))[None, :]
    err2 += np.sum(t * t, axis=1)[:, None]
    return err2


def ransac_rigid(
    pts_b: np.ndarray,
    pts_a: np.ndarray,
    inlier_distance_m: float,
    hypotheses: int = 2000,
    refits: int = 2,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``T_a_b`` from putative correspondences ``pts_b[i] ↔ pts_a[i]``; returns (T, inlier mask)."""
    M = len(pts_a)
    if M < 3:
        return np.eye(4), np.zeros(M, bool)
    rng = np.random.default_rng(seed)
    # Draw more samples than needed and keep those a rigid motion could explain.
    idx = rng.integers(0, M, size=(hypotheses * 3, 3))
    ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2])
    idx = idx[ok]
    A, B = pts_a[idx], pts_b[idx]  # (h,3,3)
    tol = 2.0 * inlier_distance_m
    good = np.ones(len(idx), bool)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        da = np.linalg.norm(A[:, i] - A[:, j], axis=1)
        db = np.linalg.norm(B[:, i] - B[:, j], axis=1)
        good &= (np.abs(da - db) < tol) & (da > 3.0 * inlier_distance_m)
    # A near-collinear triple leaves the rotation about its line free.
    area = np.linalg.norm(np.cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0]), axis=1)
    good &= area > (3.0 * inlier_distance_m) ** 2
    idx = idx[good][:hypotheses]
    if len(idx) == 0:
        return np.eye(4), np.zeros(M, bool)
    T = kabsch(pts_b[idx], pts_a[idx])  # (h,4,4)
    inl = _residuals_sq(T, pts_b, pts_a) < inlier_distance_m**2
    counts = inl.sum(axis=1)
    best = int(np.argmax(counts))
    T_best, mask = T[best], inl[best]
    for _ in range(refits):
        if mask.sum() < 3:
            break
        T_new = kabsch(pts_b[mask], pts_a[mask])
        moved = pts_b @ T_new[:3, :3].T + T_new[:3, 3]
        mask_new = np.linalg.norm(moved - pts_a, axis=1) < inlier_distance_m
        if mask_new.sum() < mask.sum():
            break
        T_best, mask = T_new, mask_new
    return T_best, mask


def degeneracy_ratio(points_a: np.ndarray, normals_a: np.ndarray) -> float:
    """λ_min/λ_max of the point-to-plane information of correspondences on a's surface.

    Rows ``[(p − c) × n / L, n]`` about the centroid c with L the RMS spread, so the ratio does
    not depend on where the frame's origin is or on the scene's size. A single plane gives 0.
    """
    p = np.asarray(points_a, np.float64)
    n = np.asarray(normals_a, np.float64)
    if len(p) < 6:
        return 0.0
    c = p.mean(axis=0)
    q = p - c
    L = float(np.sqrt(np.mean(np.sum(q * q, axis=1))))
    if L <= 0.0:
        return 0.0
    J = np.concatenate([np.cross(q, n) / L, n], axis=1)
    ev = np.linalg.eigvalsh(J.T @ J / len(p))
    return float(max(ev[0], 0.0) / ev[-1]) if ev[-1] > 0 else 0.0


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


# ---------------------------------------------------------------------------------- verification
def verify_candidate(
    frag_a_kp: FragmentKeypoints,
    frag_b_kp: FragmentKeypoints,
    pcd_a: o3d.geometry.PointCloud,
    pcd_b: o3d.geometry.PointCloud,
    params: LoopParams | None = None,
) -> LoopResult:
    """Verify that fragment b overlaps fragment a; on success ``T_a_b`` maps b into a.

    ``pcd_a`` / ``pcd_b`` are the fragments' surfaces in their own frames (see
    :func:`fragment_point_cloud`); they are not modified.
    """
    p = params or LoopParams()
    t0 = time.perf_counter()
    for name, kp in (("frag_a_kp", frag_a_kp), ("frag_b_kp", frag_b_kp)):
        if not isinstance(kp, FragmentKeypoints):
            raise LoopClosureError(f"{name} must be FragmentKeypoints, got {type(kp).__name__}")
    for name, pc in (("pcd_a", pcd_a), ("pcd_b", pcd_b)):
        if not isinstance(pc, o3d.geometry.PointCloud):
            raise LoopClosureError(f"{name} must be an open3d PointCloud, got {type(pc).__name__}")

    def fail(reason: str, **stats: float) -> LoopResult:
        return LoopResult(
            success=False,
            T_a_b=np.eye(4),
            information=np.zeros((6, 6)),
            fitness=float(stats.get("fitness", 0.0)),
            inlier_rmse_m=float(stats.get("inlier_rmse_m", float("inf"))),
            n_inliers=int(stats.get("n_inliers", 0)),
            reason=reason,
            n_matches=int(stats.get("n_matches", 0)),
            eigen_ratio=float(stats.get("eigen_ratio", 0.0)),
            seconds=time.perf_counter() - t0,
        )

    if len(frag_a_kp) < p.min_inliers or len(frag_b_kp) < p.min_inliers:
        return fail(f"too few keypoints ({len(frag_a_kp)} in a, {len(frag_b_kp)} in b; min {p.min_inliers})")
    pairs = match_descriptors(frag_a_kp.descriptors, frag_b_kp.descriptors, p.ratio, p.mutual, p.max_hamming)
    n_matches = len(pairs)
    if n_matches < p.min_inliers:
        return fail(f"{n_matches} descriptor matches (min {p.min_inliers})", n_matches=n_matches)
    pa, pb = frag_a_kp.xyz[pairs[:, 0]], frag_b_kp.xyz[pairs[:, 1]]
    T_feat, mask = ransac_rigid(pb, pa, p.inlier_distance_m, p.ransac_hypotheses, p.ransac_refits, p.seed)
    n_inl = int(mask.sum())
    if n_inl < p.min_inliers or n_inl < p.min_inlier_ratio * n_matches:
        return fail(
            f"{n_inl} RANSAC inliers of {n_matches} matches (min {p.min_inliers}, {p.min_inlier_ratio:.0%})",
            n_inliers=n_inl,
            n_matches=n_matches,
        )

    src = pcd_b.voxel_down_sample(p.icp_voxel_m)
    dst = pcd_a.voxel_down_sample(p.icp_voxel_m)
    if len(src.points) < p.min_surface_points or len(dst.points) < p.min_surface_points:
        return fail(
            f"too few surface points ({len(src.points)} in b, {len(dst.points)} in a; "
            f"min {p.min_surface_points})",
            n_inliers=n_inl,
            n_matches=n_matches,
        )
    for pc in (src, dst):
        if not pc.has_normals():
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * p.icp_voxel_m, max_nn=30))
    src_c = src.voxel_down_sample(p.icp_coarse_voxel_m)
    dst_c = dst.voxel_down_sample(p.icp_coarse_voxel_m)
    # A wrong feature alignment rarely puts the surfaces on each other: a KD-tree query on the
    # coarse clouds (milliseconds) spares the ICP that would then wander for a second.
    pre = surface_overlap(dst_c, src_c, T_feat, p.icp_distance_m)
    if pre < p.min_precheck_overlap:
        return fail(
            f"feature alignment overlaps {pre:.0%} of b's surface (min {p.min_precheck_overlap:.0%})",
            n_inliers=n_inl,
            n_matches=n_matches,
            fitness=pre,
        )
    criteria = _reg.ICPConvergenceCriteria(1e-6, 1e-6, p.icp_iterations)
    coarse = _reg.registration_icp(
        src_c, dst_c, p.icp_distance_m, T_feat, _reg.TransformationEstimationPointToPlane(), criteria
    )
    T_coarse = np.asarray(coarse.transformation)
    # The fine level hardly moves the coarse result and its fitness (at a tighter distance) is
    # lower: a coarse result that already fails either test is not worth refining.
    shift_m = float(np.linalg.norm(T_coarse[:3, 3] - T_feat[:3, 3]))
    shift_deg = _angle_deg(T_coarse[:3, :3] @ T_feat[:3, :3].T)
    if coarse.fitness < p.min_fitness or shift_m > p.max_icp_shift_m or shift_deg > p.max_icp_shift_deg:
        return fail(
            f"coarse ICP: fitness {coarse.fitness:.2f} (min {p.min_fitness}), moved the feature "
            f"alignment by {shift_m * 1e3:.0f} mm / {shift_deg:.1f}° (max {p.max_icp_shift_m * 1e3:.0f} mm"
            f" / {p.max_icp_shift_deg}°)",
            n_inliers=n_inl,
            n_matches=n_matches,
            fitness=coarse.fitness,
        )
    icp = _reg.registration_icp(
        src, dst, p.icp_fine_distance_m, T_coarse, _reg.TransformationEstimationPointToPlane(), criteria
    )
    T = np.asarray(icp.transformation).copy()
    shift_m = float(np.linalg.norm(T[:3, 3] - T_feat[:3, 3]))
    shift_deg = _angle_deg(T[:3, :3] @ T_feat[:3, :3].T)
    stats = {
        "n_inliers": n_inl,
        "n_matches": n_matches,
        "fitness": icp.fitness,
        "inlier_rmse_m": icp.inlier_rmse,
    }
    if shift_m > p.max_icp_shift_m or shift_deg > p.max_icp_shift_deg:
        return fail(
            f"ICP moved the feature alignment by {shift_m * 1e3:.0f} mm / {shift_deg:.1f}° "
            f"(max {p.max_icp_shift_m * 1e3:.0f} mm / {p.max_icp_shift_deg}°)",
            **stats,
        )
    if icp.fitness < p.min_fitness or icp.inlier_rmse > p.max_rmse_m or len(icp.correspondence_set) < 6:
        return fail(
            f"ICP fitness {icp.fitness:.2f} (min {p.min_fitness}), rmse {icp.inlier_rmse * 1e3:.1f} mm "
            f"(max {p.max_rmse_m * 1e3:.0f})",
            **stats,
        )
    corr = np.asarray(icp.correspondence_set)
    pts_a = np.asarray(dst.points)[corr[:, 1]]
    nrm_a = np.asarray(dst.normals)[corr[:, 1]]
    ratio = degeneracy_ratio(pts_a, nrm_a)
    if ratio < p.min_eigen_ratio:
        return fail(
            f"degenerate alignment: information eigenvalue ratio {ratio:.2g} (min {p.min_eigen_ratio}); "
            "the overlap does not constrain every direction (a plane?)",
            eigen_ratio=ratio,
            **stats,
        )
    info = np.asarray(
        _reg.get_information_matrix_from_point_clouds(src, dst, p.icp_fine_distance_m, T), np.float64
    ).copy()
    return LoopResult(
        True,
        T,
        info,
        float(icp.fitness),
        float(icp.inlier_rmse),
        n_inl,
        f"{n_inl}/{n_matches} feature inliers, ICP fitness {icp.fitness:.2f}, rmse "
        f"{icp.inlier_rmse * 1e3:.1f} mm, eigen ratio {ratio:.2g}",
        n_matches=n_matches,
        eigen_ratio=ratio,
        seconds=time.perf_counter() - t0,
    )


def surface_overlap(
    pcd_a: o3d.geometry.PointCloud, pcd_b: o3d.geometry.PointCloud, T_a_b: np.ndarray, distance_m: float
) -> float:
    """Fraction of b's points within ``distance_m`` of a's after ``T_a_b`` (a cheap pre-check)."""
    pa = np.asarray(pcd_a.points)
    pb = np.asarray(pcd_b.points)
    if len(pa) == 0 or len(pb) == 0:
        return 0.0
    moved = pb @ np.asarray(T_a_b)[:3, :3].T + np.asarray(T_a_b)[:3, 3]
    d, _ = cKDTree(pa).query(moved, distance_upper_bound=distance_m)
    return float(np.mean(np.isfinite(d)))
