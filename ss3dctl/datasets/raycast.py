"""Analytic spinning-LiDAR ray caster (numba).

A scene is a flat ground plane ``z = ground_z`` plus a list of *primitives*, each in its own frame
(centre, yaw about +z):

====  ==================  ==========================================================
type  shape               ``params`` row ``[cx, cy, cz, a, b, c, yaw]``
====  ==================  ==========================================================
0     oriented box        ``a, b, c`` = half sizes along local x, y, z
1     vertical cylinder   ``a`` = radius, ``c`` = half height (axis along z, capped)
2     horizontal cylinder ``a`` = radius, ``b`` = half length (axis along local y, capped) - wheels
3     ellipsoid           ``a, b, c`` = semi-axes along local x, y, z (a sphere if equal)
====  ==================  ==========================================================

Every primitive has an ``owner`` (object index ``>= 0``, or ``-1`` for clutter) and a base
intensity. Rays start at the sensor origin; beam ``b`` at elevation ``elev[b]`` and column ``k`` at
azimuth ``az0 + k * daz``. The closest hit within ``max_range`` wins, so occlusion is real and the
point density falls with range by construction.

Acceleration: each primitive gets a conservative azimuth interval (exact for boxes from their BEV
corners, from the bounding circle for round shapes) and elevation interval; primitives are binned
into a per-column candidate list (CSR), and a ray only tests the candidates of its column whose
elevation interval contains it. The cost is ``O(rays * candidates per column)``.

Besides the points, the caster returns per object ``visible`` (rays whose closest hit is the
object) and ``expected`` (rays that would hit the object if it were alone in the scene: any hit on
one of its primitives, whatever lies in front). ``1 - visible / expected`` is the occlusion
fraction. Both are counted before dropout, so they measure geometry, not sensor noise.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "BOX",
    "VCYL",
    "HCYL",
    "ELLIPSOID",
    "GROUND",
    "NO_HIT",
    "cast",
    "primitive_bounds_local",
]

BOX = 0
VCYL = 1
HCYL = 2
ELLIPSOID = 3

# Values of the hit array for points not on a primitive.
GROUND = -2
NO_HIT = -1

_EPS = 1e-9
_T_MIN = 1e-3


@njit(cache=True, inline="always")
def _slab(o, d, h, tmin, tmax):
    """Update (tmin, tmax) with slab |o + t d| <= h; returns (tmin, tmax) (tmin > tmax = miss)."""
    if abs(d) < _EPS:
        if abs(o) > h:
            return 1.0, 0.0
        return tmin, tmax
    inv = 1.0 / d
    t1 = (-h - o) * inv
    t2 = (h - o) * inv
    if t1 > t2:
        t1, t2 = t2, t1
    if t1 > tmin:
        tmin = t1
    if t2 < tmax:
        tmax = t2
    return tmin, tmax


@njit(cache=True, inline="always")
def _enter_t(tmin, tmax):
    """Closest positive parameter of an interval [tmin, tmax] (the entry, or the exit if inside)."""
    if tmin > tmax or tmax < _T_MIN:
        return np.inf
    if tmin >= _T_MIN:
        return tmin
    return tmax


@njit(cache=True, inline="always")
def _cylinder_t(ou, ov, ow, du, dv, dw, radius, half):
    """Entry parameter of a ray into the cylinder u^2 + v^2 <= radius^2, |w| <= half (its axis along w)."""
    qa = du * du + dv * dv
    qb = ou * du + ov * dv
    qc = ou * ou + ov * ov - radius * radius
    if qa < _EPS:  # parallel to the axis: inside the circle for every t, or never
        if qc > 0.0:
            return np.inf
        tmin, tmax = -np.inf, np.inf
    else:
        disc = qb * qb - qa * qc
        if disc < 0.0:
            return np.inf
        s = np.sqrt(disc)
        tmin = (-qb - s) / qa
        tmax = (-qb + s) / qa
    tmin, tmax = _slab(ow, dw, half, tmin, tmax)
    return _enter_t(tmin, tmax)


@njit(cache=True)
def _intersect(kind, ox, oy, oz, dx, dy, dz, a, b, c):
    """Ray (local origin o, local direction d) against a primitive in its own frame; inf on a miss."""
    if kind == BOX:
        tmin, tmax = -np.inf, np.inf
        tmin, tmax = _slab(ox, dx, a, tmin, tmax)
        tmin, tmax = _slab(oy, dy, b, tmin, tmax)
        tmin, tmax = _slab(oz, dz, c, tmin, tmax)
        return _enter_t(tmin, tmax)
    if kind == VCYL:
        # Circle of radius a in xy, intersected with the slab |z| <= c.
        return _cylinder_t(ox, oy, oz, dx, dy, dz, a, c)
    if kind == HCYL:
        # Axis along local y: circle in xz, slab |y| <= b.
        return _cylinder_t(ox, oz, oy, dx, dz, dy, a, b)
    # Ellipsoid: scale to the unit sphere.
    sx = ox / a
    sy = oy / b
    sz = oz / c
    ex = dx / a
    ey = dy / b
    ez = dz / c
    qa = ex * ex + ey * ey + ez * ez
    qb = sx * ex + sy * ey + sz * ez
    qc = sx * sx + sy * sy + sz * sz - 1.0
    disc = qb * qb - qa * qc
    if disc < 0.0:
        return np.inf
    s = np.sqrt(disc)
    return _enter_t((-qb - s) / qa, (-qb + s) / qa)


@njit(cache=True)
def _wrap(a):
    two_pi = 2.0 * np.pi
    a = (a + np.pi) % two_pi
    if a < 0.0:
        a += two_pi
    return a - np.pi


@njit(cache=True)
def _prepare(params, kinds):
    """Per primitive: cos/sin yaw, local sensor origin, BEV centre azimuth + half-span (rad,
    pi = all around), elevation interval."""
    n = params.shape[0]
    cs = np.empty((n, 2))
    lo = np.empty((n, 3))
    az = np.empty((n, 3))  # centre azimuth, span below, span above (relative, radians)
    el = np.empty((n, 2))
    for p in range(n):
        cx, cy, cz = params[p, 0], params[p, 1], params[p, 2]
        a, b, c, yaw = params[p, 3], params[p, 4], params[p, 5], params[p, 6]
        kind = kinds[p]
        co = np.cos(yaw)
        si = np.sin(yaw)
        cs[p, 0] = co
        cs[p, 1] = si
        # Local origin: R(-yaw) (0 - centre).
        lo[p, 0] = -cx * co - cy * si
        lo[p, 1] = cx * si - cy * co
        lo[p, 2] = -cz
        # BEV bounding radius and z half extent.
        if kind == BOX:
            rxy = np.sqrt(a * a + b * b)
            hz = c
        elif kind == VCYL:
            rxy = a
            hz = c
        elif kind == HCYL:
            rxy = np.sqrt(a * a + b * b)
            hz = a
        else:
            rxy = max(a, b)
            hz = c
        dxy = np.sqrt(cx * cx + cy * cy)
        centre_az = np.arctan2(cy, cx)
        az[p, 0] = centre_az
        if dxy <= rxy + 1e-6:
            az[p, 1] = -np.pi
            az[p, 2] = np.pi
        elif kind == BOX:
            # Exact: the footprint is convex and excludes the origin, so its span holds the centre.
            lo_d = 0.0
            hi_d = 0.0
            for k in range(4):
                sx = a if k == 0 or k == 3 else -a
                sy = b if k < 2 else -b
                px = cx + sx * co - sy * si
                py = cy + sx * si + sy * co
                dlt = _wrap(np.arctan2(py, px) - centre_az)
                if dlt < lo_d:
                    lo_d = dlt
                if dlt > hi_d:
                    hi_d = dlt
            az[p, 1] = lo_d
            az[p, 2] = hi_d
        else:
            half = np.arcsin(min(rxy / dxy, 1.0))
            az[p, 1] = -half
            az[p, 2] = half
        r_lo = max(dxy - rxy, 1e-3)
        r_hi = dxy + rxy
        z_top = cz + hz
        z_bot = cz - hz
        el[p, 1] = np.arctan2(z_top, r_lo if z_top > 0.0 else r_hi) + 1e-6
        el[p, 0] = np.arctan2(z_bot, r_lo if z_bot < 0.0 else r_hi) - 1e-6
        if dxy <= rxy + 1e-6:
            el[p, 0] = -np.pi
            el[p, 1] = np.pi
    return cs, lo, az, el


@njit(cache=True)
def _bin_columns(az, az0, daz, ncols):
    """CSR of candidate primitives per column: (start (ncols+1,), items)."""
    n = az.shape[0]
    full = ncols * daz >= 2.0 * np.pi - 1e-9
    c_lo = np.empty(n, np.int64)
    c_hi = np.empty(n, np.int64)
    for p in range(n):
        if az[p, 2] - az[p, 1] >= 2.0 * np.pi - 1e-9:
            c_lo[p] = 0
            c_hi[p] = ncols - 1
            continue
        # Column k covers azimuth az0 + k * daz; rel = wrap(angle - az0) in [-pi, pi).
        a_lo = az[p, 0] + az[p, 1]
        a_hi = az[p, 0] + az[p, 2]
        r_lo = _wrap(a_lo - az0)
        span = a_hi - a_lo
        if full and r_lo < 0.0:
            r_lo += 2.0 * np.pi
        k0 = int(np.floor(r_lo / daz))
        k1 = int(np.ceil((r_lo + span) / daz))
        c_lo[p] = k0
        c_hi[p] = k1
    counts = np.zeros(ncols + 1, np.int64)
    for p in range(n):
        for k in range(c_lo[p], c_hi[p] + 1):
            kk = k
            if full:
                kk = k % ncols
            elif k < 0 or k >= ncols:
                continue
            counts[kk + 1] += 1
    for k in range(ncols):
        counts[k + 1] += counts[k]
    fill = counts[:-1].copy()
    items = np.empty(counts[ncols], np.int64)
    for p in range(n):
        for k in range(c_lo[p], c_hi[p] + 1):
            kk = k
            if full:
                kk = k % ncols
            elif k < 0 or k >= ncols:
                continue
            items[fill[kk]] = p
            fill[kk] += 1
    return counts, items


@njit(cache=True)
def _stripe_at(px, py, stripes, road, c, s):
    """True if ground point (px, py) (LiDAR frame) lies on one of ``stripes``; ``c, s`` = cos, sin
    of the road yaw ``road[2]``."""
    rx = c * px - s * py + road[0]
    ry = s * px + c * py + road[1]
    for k in range(stripes.shape[0]):
        if abs(ry - stripes[k, 0]) <= stripes[k, 1]:
            period = stripes[k, 2]
            if period <= 0.0:
                return True
            phase = rx % period
            if phase < 0.0:
                phase += period
            if phase < stripes[k, 3]:
                return True
    return False


@njit(cache=True)
def _cast_kernel(
    params,
    kinds,
    owners,
    intens,
    n_objects,
    elev,
    az0,
    daz,
    ncols,
    max_range,
    ground_z,
    ground_intensity,
    stripes,
    road,
    stripe_intensity,
    range_noise,
    intensity_noise,
    drop,
    dropout,
):
    nb = elev.shape[0]
    cs, lo, az, el = _prepare(params, kinds)
    start, items = _bin_columns(az, az0, daz, ncols)
    n_rays = nb * ncols
    pts = np.empty((n_rays, 4), np.float32)
    hit = np.empty(n_rays, np.int32)
    visible = np.zeros(n_objects, np.int32)
    expected = np.zeros(n_objects, np.int32)
    last_seen = np.full(n_objects, -1, np.int64)
    cos_el = np.cos(elev)
    sin_el = np.sin(elev)
    n_stripes = stripes.shape[0]
    road_c = np.cos(road[2])
    road_s = np.sin(road[2])
    k_out = 0
    for col in range(ncols):
        a = az0 + col * daz
        ca = np.cos(a)
        sa = np.sin(a)
        for bm in range(nb):
            ray = col * nb + bm
            dx = cos_el[bm] * ca
            dy = cos_el[bm] * sa
            dz = sin_el[bm]
            e = elev[bm]
            best_t = max_range
            best = NO_HIT
            if dz < -_EPS:
                tg = ground_z / dz
                if tg < best_t:
                    best_t = tg
                    best = GROUND
            for q in range(start[col], start[col + 1]):
                p = items[q]
                if e < el[p, 0] or e > el[p, 1]:
                    continue
                co = cs[p, 0]
                si = cs[p, 1]
                ldx = dx * co + dy * si
                ldy = -dx * si + dy * co
                t = _intersect(
                    kinds[p], lo[p, 0], lo[p, 1], lo[p, 2], ldx, ldy, dz, params[p, 3], params[p, 4], params[p, 5]
                )
                if t >= max_range:
                    continue
                o = owners[p]
                if o >= 0 and last_seen[o] != ray:
                    last_seen[o] = ray
                    expected[o] += 1
                if t < best_t:
                    best_t = t
                    best = p
            if best == NO_HIT:
                continue
            if best >= 0 and owners[best] >= 0:
                visible[owners[best]] += 1
            if drop[ray] < dropout:
                continue
            r = best_t + range_noise[ray]
            if r < _T_MIN:
                r = _T_MIN
            px = dx * r
            py = dy * r
            if best == GROUND:
                on = n_stripes > 0 and _stripe_at(dx * best_t, dy * best_t, stripes, road, road_c, road_s)
                base = stripe_intensity if on else ground_intensity
            else:
                base = intens[best]
            v = base + intensity_noise[ray]
            if v < 0.0:
                v = 0.0
            elif v > 1.0:
                v = 1.0
            pts[k_out, 0] = px
            pts[k_out, 1] = py
            pts[k_out, 2] = dz * r
            pts[k_out, 3] = v
            hit[k_out] = best
            k_out += 1
    return pts[:k_out].copy(), hit[:k_out].copy(), visible, expected


def cast(
    params: np.ndarray,
    kinds: np.ndarray,
    owners: np.ndarray,
    intensities: np.ndarray,
    n_objects: int,
    elevations: np.ndarray,
    az0: float,
    daz: float,
    ncols: int,
    max_range: float,
    ground_z: float,
    ground_intensity: float = 0.12,
    seed: int = 0,
    range_sigma: float = 0.0,
    intensity_sigma: float = 0.0,
    dropout: float = 0.0,
    stripes: np.ndarray | None = None,
    road_pose=(0.0, 0.0, 0.0),
    stripe_intensity: float = 0.55,
):
    """Cast ``len(elevations) * ncols`` rays (column by column, beams within a column).

    Sensor noise (gaussian range noise ``range_sigma`` along the ray, gaussian intensity noise,
    ``dropout`` fraction of returns dropped) is drawn once per ray (float32) from
    ``numpy.random.default_rng(seed)``, so a call is deterministic. ``stripes (K, 4) [y, half_width, dash_period (0 = solid), dash_length]``
    are painted ground markings along x of a road frame; ``road_pose = (x, y, yaw)`` of the sensor in
    that frame. Returns ``points (K, 4) float32``, ``hit (K,) int32`` (primitive index or ``GROUND``),
    ``visible (n_objects,)`` and ``expected (n_objects,)`` (see the module docstring).
    """
    params = np.ascontiguousarray(params, np.float64).reshape(-1, 7)
    n_rays = len(elevations) * int(ncols)
    rng = np.random.default_rng(int(seed))
    range_noise = rng.standard_normal(n_rays, dtype=np.float32)
    range_noise *= np.float32(range_sigma)
    intensity_noise = rng.standard_normal(n_rays, dtype=np.float32)
    intensity_noise *= np.float32(intensity_sigma)
    drop = rng.random(n_rays, dtype=np.float32)
    stripes = np.zeros((0, 4)) if stripes is None else np.ascontiguousarray(stripes, np.float64).reshape(-1, 4)
    return _cast_kernel(
        params,
        np.ascontiguousarray(kinds, np.int64).reshape(-1),
        np.ascontiguousarray(owners, np.int64).reshape(-1),
        np.ascontiguousarray(intensities, np.float64).reshape(-1),
        int(n_objects),
        np.ascontiguousarray(elevations, np.float64),
        float(az0),
        float(daz),
        int(ncols),
        float(max_range),
        float(ground_z),
        float(ground_intensity),
        stripes,
        np.asarray(road_pose, np.float64).reshape(3),
        float(stripe_intensity),
        range_noise,
        intensity_noise,
        drop,
        float(dropout),
    )


def primitive_bounds_local(kinds: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Axis-aligned bounds ``(P, 6) [xmin, ymin, zmin, xmax, ymax, zmax]`` of primitives, in the frame
    their centres and yaws are given in (tight for yaw multiples of pi/2, conservative otherwise)."""
    kinds = np.asarray(kinds).reshape(-1)
    params = np.asarray(params, np.float64).reshape(-1, 7)
    cx, cy, cz, a, b, c, yaw = params.T
    co, si = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    ex, ey, ez = co * a + si * b, si * a + co * b, c.copy()
    vcyl = kinds == VCYL
    ex[vcyl], ey[vcyl] = a[vcyl], a[vcyl]
    hcyl = kinds == HCYL
    ez[hcyl] = a[hcyl]
    return np.stack([cx - ex, cy - ey, cz - ez, cx + ex, cy + ey, cz + ez], 1)
