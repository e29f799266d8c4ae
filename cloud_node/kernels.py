"""Compiled inner loops of the cloud's fragment fusion and mesh split (numba), with the NumPy
code as fallback.

Why: resampling a moved fragment into the world grid (:mod:`cloud_node.global_model`) was 80 %
of the cloud's time per fragment, in NumPy passes over millions of voxels (eight gathers, eight
weight products, masks and temporaries per world voxel). One compiled loop does the same
arithmetic per voxel in a single pass and releases the interpreter lock while it runs, so the
cloud's other threads (the offload worker, the ingest callbacks) are not held up by it.
Cutting an extracted mesh into the incremental mesher's regions (:mod:`cloud_node.incremental_mesh`)
is another such pass: a region per triangle, then each region's own compacted vertices. A
fragment's zero-crossing surface, which loop verification aligns (:mod:`cloud_node.loop_closure`),
is compiled for the lock: Open3D's grid extraction holds it throughout, and the slow path builds
surfaces beside the fast path's fusion.

``AVAILABLE`` is False where numba cannot be imported or ``EDGERECON_NUMBA=0`` is set, and
:func:`usable` also where numba cannot compile them here; the callers then use their NumPy
path (Open3D's extraction for the surfaces), which computes the same values (the tests compare
the two).
Compiled code is cached on disk (numba's ``cache=True``: beside this file, or in
``NUMBA_CACHE_DIR``), so only a first run on a machine pays for compiling.
"""

from __future__ import annotations

import os

import numpy as np

try:  # pragma: no cover - depends on the installation
    if os.environ.get("EDGERECON_NUMBA", "1") == "0":
        raise ImportError("disabled by EDGERECON_NUMBA=0")
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover
    numba = None
    AVAILABLE = False

__all__ = [
    "AVAILABLE",
    "accumulate_voxels",
    "block_runs",
    "bounds",
    "cell_corners",
    "compact_regions",
    "interpolate_world_voxels",
    "region_groups",
    "surface_cells",
    "surface_points",
    "warm_up",
]


def _interpolate_world_voxels(
    world_vox: np.ndarray,
    rot: np.ndarray,
    shift: np.ndarray,
    tsdf: np.ndarray,
    weight: np.ndarray,
    color: np.ndarray,
    table: np.ndarray,
    lo: np.ndarray,
    shape: np.ndarray,
    min_observed_fraction: float,
    min_weight: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Trilinear tsdf, weight and colour of the fragment at the world voxels it keeps.

    ``world_vox`` (M,3) int64 world voxel indices map into the fragment's voxel units as
    ``q = world_vox @ rot + shift``. The fragment's blocks are ``tsdf``/``weight`` (n,R,R,R) and
    ``color`` (n,R,R,R,3), indexed [block, z, y, x]; ``table`` is the dense block table over
    the blocks' bounding box (``lo``, ``shape``), -1 where there is no block. Same rules as
    ``global_model._FragmentLookup.interpolate``: a neighbour is observed where its weight is
    positive; tsdf is renormalised over the observed neighbours and colour over the observed ones
    with a colour (the edge zeroes colour away from the surface), the weight counts
    unobserved ones as 0, and a voxel is kept when the observed mass is at least
    ``min_observed_fraction`` and the weight at least ``min_weight``. Accumulates in float32
    like the NumPy path.

    Returns the kept voxels only, in their input order: (K,3) voxels, tsdf, weight, (K,3)
    colour. Why compacted here: the boolean indexing of four arrays afterwards cost a quarter
    as much as the interpolation. Each voxel's block and in-block index are found with one
    division per axis (a corner one voxel further is in the same block or the next).
    """
    R = tsdf.shape[1]
    M = world_vox.shape[0]
    vox_out = np.empty((M, 3), np.int64)
    t_out = np.empty(M, np.float64)
    w_out = np.empty(M, np.float64)
    c_out = np.empty((M, 3), np.float64)
    s0 = shape[0]
    s1 = shape[1]
    s2 = shape[2]
    one = np.float32(1.0)
    j = 0
    for i in range(M):
        gx = np.float64(world_vox[i, 0])
        gy = np.float64(world_vox[i, 1])
        gz = np.float64(world_vox[i, 2])
        qx = gx * rot[0, 0] + gy * rot[1, 0] + gz * rot[2, 0] + shift[0]
        qy = gx * rot[0, 1] + gy * rot[1, 1] + gz * rot[2, 1] + shift[1]
        qz = gx * rot[0, 2] + gy * rot[1, 2] + gz * rot[2, 2] + shift[2]
        fx0 = np.floor(qx)
        fy0 = np.floor(qy)
        fz0 = np.floor(qz)
        fx = np.float32(qx - fx0)
        fy = np.float32(qy - fy0)
        fz = np.float32(qz - fz0)
        bx = np.int64(fx0)
        by = np.int64(fy0)
        bz = np.int64(fz0)
        kx = bx // R
        ky = by // R
        kz = bz // R
        lx0 = bx - kx * R
        ly0 = by - ky * R
        lz0 = bz - kz * R
        rx0 = kx - lo[0]
        ry0 = ky - lo[1]
        rz0 = kz - lo[2]
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        a3 = np.float32(0.0)
        a4 = np.float32(0.0)
        a5 = np.float32(0.0)
        a6 = np.float32(0.0)
        for corner in range(8):
            ox = corner & 1
            oy = (corner >> 1) & 1
            oz = (corner >> 2) & 1
            rx = rx0
            lx = lx0 + ox
            if lx == R:
                rx += 1
                lx = 0
            ry = ry0
            ly = ly0 + oy
            if ly == R:
                ry += 1
                ly = 0
            rz = rz0
            lz = lz0 + oz
            if lz == R:
                rz += 1
                lz = 0
            if rx < 0 or rx >= s0 or ry < 0 or ry >= s1 or rz < 0 or rz >= s2:
                continue
            bi = table[(rx * s1 + ry) * s2 + rz]
            if bi < 0:
                continue
            wxa = fx if ox else one - fx
            wya = fy if oy else one - fy
            wza = fz if oz else one - fz
            a = wxa * wya * wza
            wv = weight[bi, lz, ly, lx]
            a2 += wv * a
            if wv > 0:
                a0 += a
                a1 += tsdf[bi, lz, ly, lx] * a
                cr = color[bi, lz, ly, lx, 0]
                cg = color[bi, lz, ly, lx, 1]
                cb = color[bi, lz, ly, lx, 2]
                if cr > 0 or cg > 0 or cb > 0:
                    a3 += cr * a
                    a4 += cg * a
                    a5 += cb * a
                    a6 += a
        mass = np.float64(a0)
        w = np.float64(a2)
        if not (mass >= min_observed_fraction - 1e-6 and w >= min_weight):
            continue
        safe = mass if mass > 0 else 1.0
        t = np.float64(a1) / safe
        vox_out[j, 0] = world_vox[i, 0]
        vox_out[j, 1] = world_vox[i, 1]
        vox_out[j, 2] = world_vox[i, 2]
        t_out[j] = min(1.0, max(-1.0, t))
        w_out[j] = w
        csafe = np.float64(a6) if a6 > 0 else 1.0
        c_out[j, 0] = np.float64(a3) / csafe
        c_out[j, 1] = np.float64(a4) / csafe
        c_out[j, 2] = np.float64(a5) / csafe
        j += 1
    return vox_out[:j], t_out[:j], w_out[:j], c_out[:j]


def _surface_cells(
    keys: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, rot: np.ndarray, shift: np.ndarray
) -> np.ndarray:
    """The world cell (floor of the moved position, in world voxels) of each near-surface
    fragment voxel (``weight > 0`` and ``|tsdf| < 1``), in block, z, y, x order: fragment voxel
    ``v`` (int, ``keys[b]·R + (x, y, z)``) lands at ``rot @ v + shift``."""
    n, R = tsdf.shape[0], tsdf.shape[1]
    count = 0
    for b in range(n):
        for z in range(R):
            for y in range(R):
                for x in range(R):
                    if weight[b, z, y, x] > 0 and abs(tsdf[b, z, y, x]) < 1.0:
                        count += 1
    cell = np.empty((count, 3), np.int64)
    j = 0
    for b in range(n):
        kx = np.float64(np.int64(keys[b, 0]) * R)
        ky = np.float64(np.int64(keys[b, 1]) * R)
        kz = np.float64(np.int64(keys[b, 2]) * R)
        for z in range(R):
            for y in range(R):
                for x in range(R):
                    if weight[b, z, y, x] > 0 and abs(tsdf[b, z, y, x]) < 1.0:
                        vx = kx + x
                        vy = ky + y
                        vz = kz + z
                        for a in range(3):
                            p = vx * rot[a, 0] + vy * rot[a, 1] + vz * rot[a, 2] + shift[a]
                            cell[j, a] = np.int64(np.floor(p))
                        j += 1
    return cell


def _cell_corners(cell: np.ndarray, blo: np.ndarray, nb: np.ndarray, R: int) -> np.ndarray:
    """Distinct corners of the (N,3) world cells as (M,3) int64 voxels, grouped by block in
    block-code order (the order of ``global_model.GlobalTSDF._cell_corners``' bitmap): the
    blocks lie within ``blo`` .. ``blo + nb - 1``.

    Why a bitmap per touched block, not one over the whole box: a fragment's cells touch a
    sixth of the blocks in their bounding box (room-noisy: 420 blocks of a 2,860-block box), and
    clearing and scanning the box's bitmap (12 M entries) cost more than marking the corners.
    """
    R3 = R * R * R
    nbx = nb[0]
    nby = nb[1]
    nbz = nb[2]
    slot = np.full(nbx * nby * nbz, -1, np.int64)  # box block -> its bitmap, -1: untouched
    # Pass 1: the blocks any corner falls in (a corner one voxel on is in this block or the next).
    for i in range(cell.shape[0]):
        kx = cell[i, 0] // R
        ky = cell[i, 1] // R
        kz = cell[i, 2] // R
        ex = 1 if cell[i, 0] - kx * R == R - 1 else 0
        ey = 1 if cell[i, 1] - ky * R == R - 1 else 0
        ez = 1 if cell[i, 2] - kz * R == R - 1 else 0
        for dx in range(ex + 1):
            for dy in range(ey + 1):
                for dz in range(ez + 1):
                    slot[((kx + dx - blo[0]) * nby + (ky + dy - blo[1])) * nbz + (kz + dz - blo[2])] = 0
    n_blocks = 0
    for b in range(slot.shape[0]):  # box order is block-code order
        if slot[b] == 0:
            slot[b] = n_blocks
            n_blocks += 1
    bitmap = np.zeros(n_blocks * R3, np.bool_)
    n = 0
    for i in range(cell.shape[0]):
        kx0 = cell[i, 0] // R
        ky0 = cell[i, 1] // R
        kz0 = cell[i, 2] // R
        lx0 = cell[i, 0] - kx0 * R
        ly0 = cell[i, 1] - ky0 * R
        lz0 = cell[i, 2] - kz0 * R
        for corner in range(8):
            kx = kx0
            lx = lx0 + (corner & 1)
            if lx == R:
                kx += 1
                lx = 0
            ky = ky0
            ly = ly0 + ((corner >> 1) & 1)
            if ly == R:
                ky += 1
                ly = 0
            kz = kz0
            lz = lz0 + ((corner >> 2) & 1)
            if lz == R:
                kz += 1
                lz = 0
            b = slot[((kx - blo[0]) * nby + (ky - blo[1])) * nbz + (kz - blo[2])]
            lin = b * R3 + lx + ly * R + lz * R * R
            if not bitmap[lin]:
                bitmap[lin] = True
                n += 1
    out = np.empty((n, 3), np.int64)
    j = 0
    for bb in range(slot.shape[0]):
        b = slot[bb]
        if b < 0:
            continue
        bx = bb // (nby * nbz)
        r2 = bb - bx * (nby * nbz)
        by = r2 // nbz
        bz = r2 - by * nbz
        ox = (bx + blo[0]) * R
        oy = (by + blo[1]) * R
        oz = (bz + blo[2]) * R
        base = b * R3
        for rem in range(R3):
            if bitmap[base + rem]:
                lz = rem // (R * R)
                r3 = rem - lz * (R * R)
                ly = r3 // R
                lx = r3 - ly * R
                out[j, 0] = ox + lx
                out[j, 1] = oy + ly
                out[j, 2] = oz + lz
                j += 1
    return out


def _bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column minimum and maximum of a non-empty (N,3) int64 array (NumPy's
    ``min(axis=0)`` and ``max(axis=0)`` over a fragment's 330k cells took 18 ms)."""
    lo = a[0].copy()
    hi = a[0].copy()
    for i in range(1, a.shape[0]):
        for k in range(3):
            v = a[i, k]
            if v < lo[k]:
                lo[k] = v
            elif v > hi[k]:
                hi[k] = v
    return lo, hi


def _block_runs(vox: np.ndarray, R: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """The blocks of (M,3) int64 world voxels that come grouped by block in block-code order
    (as :func:`cell_corners` and :func:`interpolate_world_voxels` leave them).

    Returns the (B,3) int64 block keys in order, the B+1 run starts (voxels ``starts[r]`` ..
    ``starts[r+1] - 1`` are in block ``r``), each voxel's index within its block
    (``x + y·R + z·R²``), and whether the voxels were grouped so (False: the caller sorts; the
    other results are then meaningless).
    """
    M = vox.shape[0]
    keys = np.empty((M, 3), np.int64)
    starts = np.empty(M + 1, np.int64)
    local = np.empty(M, np.int64)
    nr = 0
    px = np.int64(0)
    py = np.int64(0)
    pz = np.int64(0)
    ok = True
    for i in range(M):
        kx = vox[i, 0] // R
        ky = vox[i, 1] // R
        kz = vox[i, 2] // R
        if nr == 0 or kx != px or ky != py or kz != pz:
            if nr > 0 and not (kx > px or (kx == px and (ky > py or (ky == py and kz > pz)))):
                ok = False  # a block seen before, or out of order
            keys[nr, 0] = kx
            keys[nr, 1] = ky
            keys[nr, 2] = kz
            starts[nr] = i
            nr += 1
            px = kx
            py = ky
            pz = kz
        local[i] = (vox[i, 0] - kx * R) + (vox[i, 1] - ky * R) * R + (vox[i, 2] - kz * R) * R * R
    starts[nr] = M
    return keys[:nr], starts[: nr + 1], local, ok


def _accumulate_voxels(
    T_view: np.ndarray,
    W_view: np.ndarray,
    C_view: np.ndarray,
    base: np.ndarray,
    starts: np.ndarray,
    local: np.ndarray,
    t: np.ndarray,
    w: np.ndarray,
    c: np.ndarray,
    sign: float,
    min_weight: float,
    weight_max: float,
) -> None:
    """The running weighted average of ``global_model.GlobalTSDF._accumulate``, in place, block
    run by block run (:func:`_block_runs`): voxel ``base[r] + local[i]`` of the grid's flat
    tsdf/weight/colour views (``base``: the first voxel of run ``r``'s block there) takes
    ``sign`` × (t, w, c)[i] for the voxels ``i`` of run ``r``; a run whose ``base`` is negative
    (a block the grid does not have, on removal) is skipped. A
    voxel left under ``min_weight`` is emptied, weights are clamped at ``weight_max``."""
    for r in range(base.shape[0]):
        b = base[r]
        if b < 0:
            continue
        for i in range(starts[r], starts[r + 1]):
            k = b + local[i]
            W_old = np.float64(W_view[k])
            W_new = W_old + sign * w[i]
            if W_new >= min_weight:
                T_new = (np.float64(T_view[k]) * W_old + sign * t[i] * w[i]) / W_new
                T_view[k] = min(1.0, max(-1.0, T_new))
                for ch in range(3):
                    C_new = (np.float64(C_view[k, ch]) * W_old + sign * c[i, ch] * w[i]) / W_new
                    C_view[k, ch] = min(255.0, max(0.0, C_new))
                W_view[k] = min(W_new, weight_max)
            else:
                T_view[k] = 0.0
                W_view[k] = 0.0
                C_view[k, 0] = 0.0
                C_view[k, 1] = 0.0
                C_view[k, 2] = 0.0


# The most region cells (the regions' bounding box) counted densely by :func:`region_groups`;
# a mesh spread wider than that is grouped by sorting instead (the caller's NumPy path).
MAX_REGION_CELLS = 1 << 24


def _region_groups(V: np.ndarray, F: np.ndarray, region_size_m: float) -> tuple:
    """Group triangles by the region that holds their centroid.

    ``V`` (n,3) float64 vertices, ``F`` (m,3) int64 triangles. The centroid is
    ``(a + b + c) / 3`` and its region ``floor(centroid / region_size_m)``, as NumPy's
    ``V[F].mean(axis=1)`` computes it (the same values, so the NumPy path groups alike).
    Returns ``(ok, order, starts, xyz)``: the triangles in region order (stable: each region's
    in their order in ``F``), where each region's run starts (one more entry than regions) and
    the regions' integer coordinates (ascending in x, then y, then z). ``ok`` is False when the
    regions' bounding box has more than :data:`MAX_REGION_CELLS` cells (nothing else is filled in).
    """
    m = F.shape[0]
    rc = np.empty((m, 3), np.int64)
    for i in range(m):
        a = F[i, 0]
        b = F[i, 1]
        c = F[i, 2]
        for k in range(3):
            rc[i, k] = np.int64(np.floor(((V[a, k] + V[b, k]) + V[c, k]) / 3.0 / region_size_m))
    empty = np.zeros(0, np.int64)
    if m == 0:
        return True, empty, np.zeros(1, np.int64), np.zeros((0, 3), np.int64)
    lo, hi = bounds(rc)
    dims = hi - lo + 1
    n_cells = dims[0] * dims[1] * dims[2]
    if n_cells > MAX_REGION_CELLS:
        return False, empty, empty, np.zeros((0, 3), np.int64)
    lin = np.empty(m, np.int64)
    counts = np.zeros(n_cells, np.int64)
    for i in range(m):
        q = ((rc[i, 0] - lo[0]) * dims[1] + (rc[i, 1] - lo[1])) * dims[2] + (rc[i, 2] - lo[2])
        lin[i] = q
        counts[q] += 1
    n_regions = 0
    for q in range(n_cells):
        if counts[q]:
            n_regions += 1
    starts = np.zeros(n_regions + 1, np.int64)
    xyz = np.empty((n_regions, 3), np.int64)
    slot = np.full(n_cells, -1, np.int64)  # region number of each occupied cell
    r = 0
    for q in range(n_cells):
        if counts[q]:
            slot[q] = r
            starts[r + 1] = starts[r] + counts[q]
            xyz[r, 0] = q // (dims[1] * dims[2]) + lo[0]
            xyz[r, 1] = (q // dims[2]) % dims[1] + lo[1]
            xyz[r, 2] = q % dims[2] + lo[2]
            r += 1
    fill = starts[:-1].copy()
    order = np.empty(m, np.int64)
    for i in range(m):
        r = slot[lin[i]]
        order[fill[r]] = i
        fill[r] += 1
    return True, order, starts, xyz


def _compact_regions(
    F: np.ndarray, order: np.ndarray, starts: np.ndarray, keep: np.ndarray, n_vertices: int
) -> tuple:
    """Each kept region's triangles over its own vertices (as ``np.unique(..., return_inverse)``
    per region gives them: the region's vertex ids ascending, triangles indexing into them).

    Takes :func:`region_groups`' ``order`` and ``starts``; ``keep`` (bool per region). Returns
    ``(tri, tri_starts, verts, vert_starts)`` over the kept regions in order: local triangles
    (k,3), where each region's triangles start, the global vertex ids of each region, where
    each region's vertices start (both with one more entry than kept regions).
    """
    n_regions = starts.shape[0] - 1
    n_keep = 0
    n_tri = 0
    for r in range(n_regions):
        if keep[r]:
            n_keep += 1
            n_tri += starts[r + 1] - starts[r]
    tri = np.empty((n_tri, 3), np.int64)
    verts = np.empty(3 * n_tri, np.int64)
    tri_starts = np.zeros(n_keep + 1, np.int64)
    vert_starts = np.zeros(n_keep + 1, np.int64)
    stamp = np.full(n_vertices, -1, np.int64)  # the last region that listed a vertex
    local = np.empty(n_vertices, np.int64)
    j = 0
    t = 0
    v = 0
    for r in range(n_regions):
        if not keep[r]:
            continue
        v0 = v
        for s in range(starts[r], starts[r + 1]):
            i = order[s]
            for k in range(3):
                x = F[i, k]
                if stamp[x] != r:
                    stamp[x] = r
                    verts[v] = x
                    v += 1
        verts[v0:v] = np.sort(verts[v0:v])
        for q in range(v0, v):
            local[verts[q]] = q - v0
        for s in range(starts[r], starts[r + 1]):
            i = order[s]
            for k in range(3):
                tri[t, k] = local[F[i, k]]
            t += 1
        j += 1
        tri_starts[j] = t
        vert_starts[j] = v
    return tri, tri_starts, verts[:v].copy(), vert_starts


MAX_SURFACE_TABLE = 1 << 22  # blocks in a fragment's bounding box, beyond which: Open3D's extraction


def _surface_points(
    keys: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, color: np.ndarray, th: float
) -> tuple:
    """Zero-crossing surface points of a block set, as Open3D's ``VoxelBlockGrid.extract_point_cloud``
    finds them, without holding the interpreter lock (Open3D's holds it throughout: a thread
    fusing beside it ran 3× slower here).

    ``keys`` (n,3) int32 block coordinates; ``tsdf``/``weight`` (n,R,R,R) float32 in [z,y,x]
    order; ``color`` (n,R,R,R,3) float32 in 0..255; ``th``: Open3D's weight threshold (a voxel
    counts when its weight is above it). For every voxel counted and each of its +x, +y, +z
    neighbours (in its block or the next) counted with the other sign: a point where the
    distance crosses zero, in voxel units; a normal interpolated between the two voxels'
    central-difference gradients (a component is 0 where a neighbour's block is missing), then
    normalised; the colour interpolated, in 0..1. Returns ``(ok, points, normals, colors)``
    (points in voxels: times the voxel size gives metres), in block, voxel, axis order; ``ok``
    is False when the blocks' bounding box exceeds :data:`MAX_SURFACE_TABLE` blocks.
    """
    n = keys.shape[0]
    R = tsdf.shape[1]
    empty = np.zeros((0, 3), np.float32)
    if n == 0:
        return True, empty, empty, empty
    lo, hi = bounds(keys.astype(np.int64))  # (int64: the table's size must not overflow)
    d0 = hi[0] - lo[0] + 3  # a margin of one block each side: neighbours need no bounds test
    d1 = hi[1] - lo[1] + 3
    d2 = hi[2] - lo[2] + 3
    if d0 * d1 * d2 > MAX_SURFACE_TABLE:
        return False, empty, empty, empty
    table = np.full(d0 * d1 * d2, -1, np.int64)
    for b in range(n):
        table[((keys[b, 0] - lo[0] + 1) * d1 + (keys[b, 1] - lo[1] + 1)) * d2 + (keys[b, 2] - lo[2] + 1)] = b
    # Each block's 27 neighbours (dx, dy, dz in -1..1), -1 where missing.
    nb = np.full((n, 27), -1, np.int64)
    for b in range(n):
        for dz in range(-1, 2):
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    q = ((keys[b, 0] - lo[0] + 1 + dx) * d1 + (keys[b, 1] - lo[1] + 1 + dy)) * d2 + (
                        keys[b, 2] - lo[2] + 1 + dz
                    )
                    nb[b, (dx + 1) + (dy + 1) * 3 + (dz + 1) * 9] = table[q]
    points = normals = colors = empty
    g0 = np.zeros(3, np.float32)
    g1 = np.zeros(3, np.float32)
    count = 0
    for fill in range(2):  # count the points, then make them
        if fill:
            points = np.empty((count, 3), np.float32)
            normals = np.empty((count, 3), np.float32)
            colors = np.empty((count, 3), np.float32)
        j = 0
        for b in range(n):
            for z in range(R):
                for y in range(R):
                    for x in range(R):
                        if not weight[b, z, y, x] > th:
                            continue
                        t0 = tsdf[b, z, y, x]
                        have_g0 = False
                        for a in range(3):
                            bi, xi, yi, zi = _voxel_at(nb, b, x + (a == 0), y + (a == 1), z + (a == 2), R)
                            if bi < 0:
                                continue
                            t1 = tsdf[bi, zi, yi, xi]
                            if not (weight[bi, zi, yi, xi] > th and t1 * t0 < 0):
                                continue
                            if not fill:
                                count += 1
                                continue
                            if not have_g0:
                                _gradient(tsdf, nb, b, x, y, z, R, g0)
                                have_g0 = True
                            _gradient(tsdf, nb, bi, xi, yi, zi, R, g1)
                            ratio = (0.0 - t0) / (t1 - t0)
                            points[j, 0] = (keys[b, 0] * R + x) + (ratio if a == 0 else 0.0)
                            points[j, 1] = (keys[b, 1] * R + y) + (ratio if a == 1 else 0.0)
                            points[j, 2] = (keys[b, 2] * R + z) + (ratio if a == 2 else 0.0)
                            nx = (1 - ratio) * g0[0] + ratio * g1[0]
                            ny = (1 - ratio) * g0[1] + ratio * g1[1]
                            nz = (1 - ratio) * g0[2] + ratio * g1[2]
                            norm = np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-5
                            normals[j, 0] = nx / norm
                            normals[j, 1] = ny / norm
                            normals[j, 2] = nz / norm
                            for c in range(3):
                                colors[j, c] = (
                                    (1 - ratio) * color[b, z, y, x, c] + ratio * color[bi, zi, yi, xi, c]
                                ) / 255.0
                            j += 1
    return True, points, normals, colors


def _voxel_at(nb: np.ndarray, b: int, x: int, y: int, z: int, R: int) -> tuple:
    """Voxel (x, y, z) of block ``b``'s lattice, each coordinate in -1..R (one step into a
    neighbouring block at most): ``(block, x, y, z)`` within that block, block -1 if missing."""
    ox = 2 if x == R else (0 if x < 0 else 1)
    oy = 2 if y == R else (0 if y < 0 else 1)
    oz = 2 if z == R else (0 if z < 0 else 1)
    if ox == 1 and oy == 1 and oz == 1:
        return b, x, y, z
    return nb[b, ox + oy * 3 + oz * 9], x - (ox - 1) * R, y - (oy - 1) * R, z - (oz - 1) * R


def _gradient(
    tsdf: np.ndarray, nb: np.ndarray, b: int, x: int, y: int, z: int, R: int, out: np.ndarray
) -> None:
    """Central differences of the distance at voxel (x, y, z) of block ``b`` into ``out``; an
    axis whose neighbour on either side lies in a missing block gets 0."""
    for a in range(3):
        bp, xp, yp, zp = _voxel_at(nb, b, x + (a == 0), y + (a == 1), z + (a == 2), R)
        bn, xn, yn, zn = _voxel_at(nb, b, x - (a == 0), y - (a == 1), z - (a == 2), R)
        out[a] = tsdf[bp, zp, yp, xp] - tsdf[bn, zn, yn, xn] if bp >= 0 and bn >= 0 else 0.0


if AVAILABLE:
    _jit = numba.njit(cache=True, nogil=True)
    interpolate_world_voxels = _jit(_interpolate_world_voxels)
    cell_corners = _jit(_cell_corners)
    surface_cells = _jit(_surface_cells)
    accumulate_voxels = _jit(_accumulate_voxels)
    block_runs = _jit(_block_runs)
    bounds = _jit(_bounds)
    region_groups = _jit(_region_groups)
    compact_regions = _jit(_compact_regions)
    _voxel_at = _jit(_voxel_at)
    _gradient = _jit(_gradient)
    surface_points = _jit(_surface_points)
else:  # pragma: no cover
    interpolate_world_voxels = _interpolate_world_voxels
    cell_corners = _cell_corners
    surface_cells = _surface_cells
    accumulate_voxels = _accumulate_voxels
    block_runs = _block_runs
    bounds = _bounds
    region_groups = _region_groups
    compact_regions = _compact_regions
    surface_points = _surface_points


_ready: bool | None = None  # None: not tried yet; False: numba failed here, NumPy it is


def usable() -> bool:
    """Whether the compiled kernels can be used: numba is there and they compiled (tried once,
    on the first call; numba can fail at that point, e.g. with no writable cache directory)."""
    global _ready
    if _ready is None:
        if not AVAILABLE:
            _ready = False
        else:
            try:
                _compile_all()
                _ready = True
            except Exception as e:  # any failure of numba's: the NumPy path is always there
                import logging

                logging.getLogger("edgerecon.kernels").warning(
                    "compiled fusion kernels unusable (%s: %s); fusing with NumPy", type(e).__name__, e
                )
                _ready = False
    return _ready


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel for the argument types fusion passes,
    so that the first fragment does not wait for it; returns the seconds it took (0 without
    usable kernels). Run once at a service's start."""
    import time

    t0 = time.perf_counter()
    return time.perf_counter() - t0 if usable() else 0.0


def _compile_all() -> None:
    """Call every kernel once on tiny inputs of the types fusion passes them."""
    R = 2
    keys = np.zeros((1, 3), np.int32)
    tsdf = np.zeros((1, R, R, R), np.float32)
    weight = np.ones((1, R, R, R), np.float32)
    color = np.zeros((1, R, R, R, 3), np.float32)
    rot = np.eye(3)
    shift = np.zeros(3)
    cell = surface_cells(keys, tsdf, weight, rot, shift)
    bounds(cell)
    blo = np.zeros(3, np.int64)
    nb = np.full(3, 2, np.int64)
    vox = cell_corners(cell, blo, nb, R)
    table = np.zeros(1, np.int64)
    vox, t, w, c = interpolate_world_voxels(
        vox, rot, shift, tsdf, weight, color, table, blo, np.ones(3, np.int64), 0.5, 1e-3
    )
    keys, starts, local, _ok = block_runs(vox, R)
    T_view = np.zeros(max(1, vox.shape[0]) * R**3, np.float32)
    accumulate_voxels(
        T_view,
        T_view.copy(),
        np.zeros((T_view.shape[0], 3), np.float32),
        np.zeros(keys.shape[0], np.int64),
        starts,
        local,
        t,
        w,
        c,
        1.0,
        1e-3,
        1e4,
    )
    V = np.zeros((3, 3), np.float64)
    F = np.arange(3, dtype=np.int64).reshape(1, 3)
    _ok, order, rstarts, _xyz = region_groups(V, F, 0.5)
    compact_regions(F, order, rstarts, np.ones(rstarts.shape[0] - 1, np.bool_), 3)
    surface_points(np.zeros((1, 3), np.int32), tsdf, weight, color, 0.5)
