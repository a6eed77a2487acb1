"""Compiled kernel of the splashsurf baseline's smoothed mesh: exact point–triangle distances on node blocks.

``triangle_distances_py`` is the plain-Python loop and ``triangle_distances`` the same
loop compiled; :func:`o3d_fluidsurf.baselines.splat_kernels` picks one of the two.
"""

from __future__ import annotations

import math

from o3d_fluidsurf.kernels.runtime import njit


def point_segment_d2_py(px, py, pz, ax, ay, az, bx, by, bz):  # pragma: no cover - compiled
    """Squared distance from a point to the segment ab (a point when a = b)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    ll = abx * abx + aby * aby + abz * abz
    t = 0.0
    if ll > 0.0:
        t = min(1.0, max(0.0, ((px - ax) * abx + (py - ay) * aby + (pz - az) * abz) / ll))
    ex, ey, ez = px - (ax + t * abx), py - (ay + t * aby), pz - (az + t * abz)
    return ex * ex + ey * ey + ez * ez


def point_triangle_d2_py(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):  # pragma: no cover - compiled
    """Squared distance from a point to a triangle (Ericson, Real-Time Collision Detection §5.1.5)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    nx, ny, nz = aby * acz - abz * acy, abz * acx - abx * acz, abx * acy - aby * acx
    scale = abx * abx + aby * aby + abz * abz + acx * acx + acy * acy + acz * acz
    if nx * nx + ny * ny + nz * nz <= 1e-24 * scale * scale:
        # a degenerate (zero-area) triangle, which smoothed meshes can contain: the
        # formulas below would divide by zero; its nearest point lies on an edge
        return min(
            point_segment_d2(px, py, pz, ax, ay, az, bx, by, bz),
            point_segment_d2(px, py, pz, bx, by, bz, cx, cy, cz),
            point_segment_d2(px, py, pz, cx, cy, cz, ax, ay, az),
        )
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        qx, qy, qz = ax, ay, az
    else:
        bpx, bpy, bpz = px - bx, py - by, pz - bz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        if d3 >= 0.0 and d4 <= d3:
            qx, qy, qz = bx, by, bz
        else:
            vc = d1 * d4 - d3 * d2
            if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
                t = d1 / (d1 - d3)
                qx, qy, qz = ax + t * abx, ay + t * aby, az + t * abz
            else:
                cpx, cpy, cpz = px - cx, py - cy, pz - cz
                d5 = abx * cpx + aby * cpy + abz * cpz
                d6 = acx * cpx + acy * cpy + acz * cpz
                if d6 >= 0.0 and d5 <= d6:
                    qx, qy, qz = cx, cy, cz
                else:
                    vb = d5 * d2 - d1 * d6
                    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
                        t = d2 / (d2 - d6)
                        qx, qy, qz = ax + t * acx, ay + t * acy, az + t * acz
                    else:
                        va = d3 * d6 - d5 * d4
                        if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
                            t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
                            qx, qy, qz = bx + t * (cx - bx), by + t * (cy - by), bz + t * (cz - bz)
                        else:
                            den = 1.0 / (va + vb + vc)
                            v = vb * den
                            w = vc * den
                            qx = ax + abx * v + acx * w
                            qy = ay + aby * v + acy * w
                            qz = az + abz * v + acz * w
    ex, ey, ez = px - qx, py - qy, pz - qz
    return ex * ex + ey * ey + ez * ez


def triangle_distances_py(v, tris, reach, block_coords, lo, index, dist):  # pragma: no cover - compiled
    """``dist[node] = min(dist, |node − triangle|)`` for nodes in each triangle's box ± reach.

    Serial: triangles overlap in nodes, and a min has no race-free parallel form here
    without atomics; it is ~(2·reach + 2)³ point–triangle tests per triangle.
    """
    r2 = reach * reach
    nx, ny, nz = index.shape
    for t in range(tris.shape[0]):
        a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
        i0 = int(math.ceil(min(v[a, 0], v[b, 0], v[c, 0]) - reach))
        i1 = int(math.floor(max(v[a, 0], v[b, 0], v[c, 0]) + reach))
        j0 = int(math.ceil(min(v[a, 1], v[b, 1], v[c, 1]) - reach))
        j1 = int(math.floor(max(v[a, 1], v[b, 1], v[c, 1]) + reach))
        k0 = int(math.ceil(min(v[a, 2], v[b, 2], v[c, 2]) - reach))
        k1 = int(math.floor(max(v[a, 2], v[b, 2], v[c, 2]) + reach))
        for i in range(i0, i1 + 1):
            bi = (i >> 3) - lo[0]
            if bi < 0 or bi >= nx:
                continue
            for j in range(j0, j1 + 1):
                bj = (j >> 3) - lo[1]
                if bj < 0 or bj >= ny:
                    continue
                for k in range(k0, k1 + 1):
                    bk = (k >> 3) - lo[2]
                    if bk < 0 or bk >= nz:
                        continue
                    blk = index[bi, bj, bk]
                    if blk < 0:
                        continue
                    d2 = point_triangle_d2(
                        float(i),
                        float(j),
                        float(k),
                        v[a, 0],
                        v[a, 1],
                        v[a, 2],
                        v[b, 0],
                        v[b, 1],
                        v[b, 2],
                        v[c, 0],
                        v[c, 1],
                        v[c, 2],
                    )
                    if d2 < r2:
                        flat = ((blk * 8 + (i & 7)) * 8 + (j & 7)) * 8 + (k & 7)
                        d = math.sqrt(d2)
                        dist[flat] = min(dist[flat], d)


point_segment_d2 = njit(cache=True, nogil=True, inline="always")(point_segment_d2_py)
point_triangle_d2 = njit(cache=True, nogil=True, inline="always")(point_triangle_d2_py)
triangle_distances = njit(cache=True, nogil=True)(triangle_distances_py)
