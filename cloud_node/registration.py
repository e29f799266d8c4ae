"""Global registration of two surfaces with no prior: FPFH + RANSAC, refined by ICP.

Used by the cloud to place an edge's map (in the edge's own frame) against the world map, and
to verify loop closures. Returns a result object, never ``[success, T, info]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from pydantic import BaseModel, ConfigDict, Field

_reg = o3d.pipelines.registration


class RegistrationParams(BaseModel):
    """Settings of the cloud's global registration (``cloud.registration``)."""

    model_config = ConfigDict(extra="forbid")  # a misspelt option is an error, not ignored

    voxel_m: float = Field(0.05, gt=0, description="downsampling voxel for features")
    fpfh_radius_factor: float = Field(5.0, gt=0, description="FPFH feature radius as a multiple of voxel_m")
    ransac_iterations: int = Field(200_000, ge=1000, description="most RANSAC iterations of feature matching")
    ransac_confidence: float = Field(
        0.999, gt=0, lt=1, description="RANSAC's desired probability of success (it stops early once reached)"
    )
    icp_distance_m: float = Field(0.04, gt=0, description="coarse ICP correspondence distance in metres")
    icp_fine_distance_m: float = Field(
        0.02, gt=0, description="fine ICP correspondence distance in metres (also for the information matrix)"
    )
    min_points: int = Field(
        500, ge=10, description="fewest downsampled points each map needs before registration is tried"
    )
    min_fitness: float = Field(0.5, ge=0, le=1, description="ICP inlier fraction of the source")
    max_rmse_m: float = Field(
        0.02, gt=0, description="largest ICP inlier RMSE in metres to accept the alignment"
    )
    seed: int = Field(0, description="random seed of RANSAC, for repeatable results")


@dataclass
class RegistrationResult:
    success: bool
    T_target_source: np.ndarray
    fitness: float
    inlier_rmse_m: float
    ransac_fitness: float
    information: np.ndarray
    reason: str


def _prepare(pcd: o3d.geometry.PointCloud, p: RegistrationParams):
    down = pcd.voxel_down_sample(p.voxel_m)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.voxel_m * 2.0, max_nn=30))
    fpfh = _reg.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=p.voxel_m * p.fpfh_radius_factor, max_nn=100)
    )
    return down, fpfh


def prepare_features(
    pcd: o3d.geometry.PointCloud, params: RegistrationParams | None = None
) -> tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature]:
    """Downsampled cloud (with normals) and its FPFH features, as :func:`register_global` uses.

    Why public: the cloud registers several unjoined edges against the same world map in one
    pass; computing the world's features once for all of them halves the cost with two edges.
    """
    return _prepare(pcd, params or RegistrationParams())


def register_global(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    params: RegistrationParams | None = None,
    target_features: tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature] | None = None,
) -> RegistrationResult:
    """Find ``T_target_source`` aligning ``source`` onto ``target`` without an initial guess.

    ``target_features``: ``prepare_features(target, params)`` when the caller already has it.
    """
    p = params or RegistrationParams()
    fail = RegistrationResult(False, np.eye(4), 0.0, float("inf"), 0.0, np.zeros((6, 6)), "")
    src, src_f = _prepare(source, p)
    dst, dst_f = target_features if target_features is not None else _prepare(target, p)
    if len(src.points) < p.min_points or len(dst.points) < p.min_points:
        fail.reason = f"too few points ({len(src.points)} source, {len(dst.points)} target)"
        return fail
    o3d.utility.random.seed(p.seed)
    dist = p.voxel_m * 1.5
    ransac = _reg.registration_ransac_based_on_feature_matching(
        src,
        dst,
        src_f,
        dst_f,
        True,
        dist,
        _reg.TransformationEstimationPointToPoint(False),
        3,
        [
            _reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            _reg.CorrespondenceCheckerBasedOnDistance(dist),
        ],
        _reg.RANSACConvergenceCriteria(p.ransac_iterations, p.ransac_confidence),
    )
    icp = refine_icp(src, dst, ransac.transformation, p)
    info = _reg.get_information_matrix_from_point_clouds(src, dst, p.icp_fine_distance_m, icp.transformation)
    ok = icp.fitness >= p.min_fitness and icp.inlier_rmse <= p.max_rmse_m
    reason = (
        f"icp fitness {icp.fitness:.3f} (min {p.min_fitness}), rmse {icp.inlier_rmse * 1e3:.1f} mm "
        f"(max {p.max_rmse_m * 1e3:.0f}), ransac fitness {ransac.fitness:.3f}"
    )
    return RegistrationResult(
        bool(ok),
        np.asarray(icp.transformation).copy(),
        float(icp.fitness),
        float(icp.inlier_rmse),
        float(ransac.fitness),
        np.asarray(info).copy(),
        reason,
    )


def refine_icp(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    T_init: np.ndarray,
    params: RegistrationParams | None = None,
) -> _reg.RegistrationResult:
    """Point-to-plane ICP, coarse then fine correspondence distance."""
    p = params or RegistrationParams()
    for pcd in (source, target):
        if not pcd.has_normals():
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.voxel_m * 2.0, max_nn=30))
    T = np.asarray(T_init)
    res = None
    for d in (p.icp_distance_m, p.icp_fine_distance_m):
        res = _reg.registration_icp(
            source,
            target,
            d,
            T,
            _reg.TransformationEstimationPointToPlane(),
            _reg.ICPConvergenceCriteria(max_iteration=30),
        )
        T = res.transformation
    assert res is not None
    return res
