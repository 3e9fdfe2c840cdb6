"""Scene geometry and analytic ray casting (nearest hit wins).

Conventions:
- World frame: right-handed, **z up**, metres.
- Cameras follow COLMAP: x right, y down, z forward; ``cam_from_world = (R, t)`` maps a world point
  ``X`` to ``R @ X + t`` in the camera frame.
- Pixel coordinates have the pixel-CENTRE origin: pixel ``(0, 0)``'s centre is ``(0, 0)``; a pixel
  ``(u, v)`` with depth ``z`` is the camera point ``z * K^-1 [u, v, 1]``. (COLMAP's origin is the pixel
  corner: add 0.5 to write to COLMAP; :mod:`sem_sfm.scenes.gt` does that for the written models.)
- Depth is z-depth (distance along the optical axis), not distance along the ray.

Primitives: :class:`Planar` (rectangle or disk), :class:`Sphere`, :class:`Cylinder` (open tube; add
:class:`Planar` disks as caps). Each carries a :class:`Material`. Intersections are closed-form;
for a plane, inverse depth and the projective surface coordinates are affine / separable in the
pixel coordinates, which keeps casting a few array operations per primitive over its screen
bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NEAR = 0.05  # metres: hits closer than this to the camera plane are ignored


@dataclass
class Material:
    """How a surface looks. Surface coordinates ``(s, t)`` (metres) map to texture periods by
    ``uv = rot(angle) @ (s, t) / tile_m + offset``."""

    texture: tuple  # (kind, index) or (kind, index, texels) key into a TextureBank; ("photo", i) for photos
    tile_m: float = 1.0  # metres covered by one texture period
    angle: float = 0.0  # rotation of the texture on the surface, radians
    offset: tuple[float, float] = (0.0, 0.0)  # texture offset in periods
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # multiplies the texture colour

    def uv_matrix(self) -> np.ndarray:
        """``(2, 3)`` affine map from ``(s, t, 1)`` to ``uv``."""
        c, s = np.cos(self.angle), np.sin(self.angle)
        m = np.array([[c, -s, 0.0], [s, c, 0.0]]) / self.tile_m
        m[:, 2] = self.offset
        return m


@dataclass
class Planar:
    """A rectangle ``origin + s*axis_u + t*axis_v`` with ``0<=s<=size[0], 0<=t<=size[1]``, or a disk
    (``disk=True``) of radius ``size[0]`` centred at ``origin`` (``s, t`` then range over the disk)."""

    origin: np.ndarray  # (3,) world
    axis_u: np.ndarray  # (3,) unit
    axis_v: np.ndarray  # (3,) unit, orthogonal to axis_u
    size: tuple[float, float]
    material: Material
    disk: bool = False

    def __post_init__(self):
        self.origin = np.asarray(self.origin, np.float64)
        self.axis_u = _unit(self.axis_u)
        self.axis_v = _unit(self.axis_v)
        if abs(float(self.axis_u @ self.axis_v)) > 1e-9:
            raise ValueError("Planar: axis_u and axis_v must be orthogonal")

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_u, self.axis_v)

    def hull(self) -> np.ndarray:
        """``(M, 3)`` points whose convex hull contains the primitive (for screen bounds)."""
        o, a, b = self.origin, self.axis_u, self.axis_v
        if self.disk:
            r = self.size[0]
            return np.stack([o + r * (sa * a + sb * b) for sa in (-1, 1) for sb in (-1, 1)])
        su, sv = self.size
        return np.stack([o, o + su * a, o + sv * b, o + su * a + sv * b])


@dataclass
class Sphere:
    """A sphere; surface coordinates are ``s = r * longitude``, ``t = r * latitude`` (metres)."""

    center: np.ndarray  # (3,) world
    radius: float
    material: Material

    def __post_init__(self):
        self.center = np.asarray(self.center, np.float64)

    def hull(self) -> np.ndarray:
        r = self.radius
        return np.array([self.center + r * np.array([x, y, z]) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])


@dataclass
class Cylinder:
    """An open tube of ``radius`` from ``base`` along unit ``axis`` for ``height``; seen from inside
    too. Surface coordinates: ``s = r * angle`` around the axis, ``t`` = height above the base."""

    base: np.ndarray  # (3,) world, centre of the bottom circle
    axis: np.ndarray  # (3,) unit
    radius: float
    height: float
    material: Material

    def __post_init__(self):
        self.base = np.asarray(self.base, np.float64)
        self.axis = _unit(self.axis)

    def frame(self) -> tuple[np.ndarray, np.ndarray]:
        e = self.axis
        ref = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = _unit(ref - (ref @ e) * e)
        return e1, np.cross(e, e1)

    def hull(self) -> np.ndarray:
        e1, e2 = self.frame()
        r = self.radius
        pts = []
        for h in (0.0, self.height):
            for a in (-1, 1):
                for b in (-1, 1):
                    pts.append(self.base + h * self.axis + r * (a * e1 + b * e2))
        return np.array(pts)


Primitive = Planar | Sphere | Cylinder


@dataclass
class Scene:
    """Primitives plus lighting. Shading is Lambertian with one directional light and ambient term,
    two-sided (``|n . l|``) and view-independent, so corresponding pixels agree photometrically."""

    primitives: list = field(default_factory=list)
    light_dir: tuple[float, float, float] = (0.3, 0.2, 1.0)  # world direction towards the light
    ambient: float = 0.45  # shade = ambient + diffuse * |n . l|
    diffuse: float = 0.55
    sky: tuple[tuple[float, float, float], tuple[float, float, float]] | None = (
        (0.75, 0.82, 0.92),
        (0.45, 0.6, 0.85),
    )  # (horizon, zenith) colours for rays that hit nothing; None = black
    name: str = ""

    def add(self, *prims) -> "Scene":
        for p in prims:
            if isinstance(p, (list, tuple)):
                self.primitives.extend(p)
            else:
                self.primitives.append(p)
        return self


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------- ray casting


@dataclass
class Hits:
    """Per-pixel results of :func:`raycast` over a grid of ``h x w`` sample points.

    All maps are ``(h, w)``: ``depth`` float64 z-depth (0 = nothing hit), ``prim`` int32 primitive index
    (-1 = nothing), ``s``/``t`` float64 surface coordinates (metres), ``shade`` float32 Lambertian
    factor, ``cos`` float32 ``|cos|`` of the angle between the ray and the surface normal.
    """

    depth: np.ndarray
    prim: np.ndarray
    s: np.ndarray
    t: np.ndarray
    shade: np.ndarray
    cos: np.ndarray


def _screen_box(hull_c: np.ndarray, K: np.ndarray, us: np.ndarray, vs: np.ndarray):
    """Index ranges ``(x0, x1, y0, y1)`` of the grid that the camera-frame hull may cover, or None."""
    front = hull_c[:, 2] >= NEAR
    if not front.any():
        return None
    pts = [hull_c[front]]
    if not front.all():  # clip the hull against the near plane: add edge crossings
        fr, bk = hull_c[front], hull_c[~front]
        a = fr[:, None, :]
        b = bk[None, :, :]
        lam = (a[..., 2] - NEAR) / (a[..., 2] - b[..., 2])
        pts.append((a + lam[..., None] * (b - a)).reshape(-1, 3))
    p = np.concatenate(pts)
    x = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 1] * p[:, 1] / p[:, 2] + K[0, 2]
    y = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    x0 = np.searchsorted(us, x.min() - 1.0)
    x1 = np.searchsorted(us, x.max() + 1.0, side="right")
    y0 = np.searchsorted(vs, y.min() - 1.0)
    y1 = np.searchsorted(vs, y.max() + 1.0, side="right")
    if x0 >= x1 or y0 >= y1:
        return None
    return int(x0), int(x1), int(y0), int(y1)


def raycast(scene: Scene, K: np.ndarray, R: np.ndarray, t: np.ndarray, us: np.ndarray, vs: np.ndarray) -> Hits:
    """Cast one ray per grid point ``(us[j], vs[i])`` (pixel-centre coordinates) and keep the nearest hit.

    Args:
        K: ``(3, 3)`` intrinsics (zero skew). R, t: ``cam_from_world`` rotation ``(3, 3)``, translation ``(3,)``.
        us: ``(w,)`` increasing x coordinates; vs: ``(h,)`` increasing y coordinates.
    """
    K = np.asarray(K, np.float64)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    us = np.asarray(us, np.float64)
    vs = np.asarray(vs, np.float64)
    h, w = len(vs), len(us)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(K[0, 1]) > 1e-12:
        raise ValueError("raycast: K must have zero skew")
    # ray direction at z = 1 for grid point (i, j): (dx[j], dy[i], 1)
    dx = (us - cx) / fx  # (w,)
    dy = (vs - cy) / fy  # (h,)
    light = R @ _unit(scene.light_dir)  # camera frame
    inv = np.zeros((h, w))  # best inverse depth so far (0 = nothing)
    prim = np.full((h, w), -1, np.int32)
    S = np.zeros((h, w))
    T = np.zeros((h, w))
    shade = np.zeros((h, w), np.float32)
    cosm = np.zeros((h, w), np.float32)

    for k, p in enumerate(scene.primitives):
        box = _screen_box(p.hull() @ R.T + t, K, us, vs)
        if box is None:
            continue
        x0, x1, y0, y1 = box
        ddx = dx[x0:x1][None, :]
        ddy = dy[y0:y1][:, None]
        sub = (slice(y0, y1), slice(x0, x1))
        if isinstance(p, Planar):
            o = R @ p.origin + t
            n = R @ p.normal
            a = R @ p.axis_u
            b = R @ p.axis_v
            no = n @ o
            if abs(no) < 1e-12:  # plane through the camera centre: seen edge-on
                continue
            nd = n[0] * ddx + n[1] * ddy + n[2]  # n . d, (hh, ww)
            winv = nd / no  # inverse depth
            ok = (winv > inv[sub]) & (winv < 1.0 / NEAR) & (winv > 0)
            if not ok.any():
                continue
            z = 1.0 / np.where(ok, winv, 1.0)
            s = z * (a[0] * ddx + a[1] * ddy + a[2]) - a @ o
            tt = z * (b[0] * ddx + b[1] * ddy + b[2]) - b @ o
            if p.disk:
                ok &= s * s + tt * tt <= p.size[0] ** 2
            else:
                ok &= (s >= 0) & (s <= p.size[0]) & (tt >= 0) & (tt <= p.size[1])
            if not ok.any():
                continue
            dnorm = np.sqrt(ddx * ddx + ddy * ddy + 1.0)
            c = np.abs(nd) / dnorm
            sh = scene.ambient + scene.diffuse * abs(float(n @ light))
            _update(sub, ok, k, winv, s, tt, sh, c, inv, prim, S, T, shade, cosm)
        elif isinstance(p, Sphere):
            cc = R @ p.center + t
            dd = ddx * ddx + ddy * ddy + 1.0
            dc = ddx * cc[0] + ddy * cc[1] + cc[2]
            c2 = cc @ cc - p.radius**2
            disc = dc * dc - dd * c2
            hit = disc >= 0
            sq = np.sqrt(np.where(hit, disc, 0.0))
            z = (dc - sq) / dd if c2 > 0 else (dc + sq) / dd
            ok = hit & (z > NEAR)
            zs = np.where(ok, z, 1.0)
            winv = 1.0 / zs
            ok &= winv > inv[sub]
            if not ok.any():
                continue
            qx, qy, qz = zs * ddx - cc[0], zs * ddy - cc[1], zs - cc[2]
            # local frame: world x, y, z axes in the camera frame
            ex, ey, ez = R[:, 0], R[:, 1], R[:, 2]
            lx = qx * ex[0] + qy * ex[1] + qz * ex[2]
            ly = qx * ey[0] + qy * ey[1] + qz * ey[2]
            lz = qx * ez[0] + qy * ez[1] + qz * ez[2]
            r = p.radius
            s = r * np.arctan2(ly, lx)
            tt = r * np.arcsin(np.clip(lz / r, -1, 1))
            ndl = np.abs(qx * light[0] + qy * light[1] + qz * light[2]) / r
            c = np.abs(qx * ddx + qy * ddy + qz) / (r * np.sqrt(dd))
            sh = scene.ambient + scene.diffuse * ndl
            _update(sub, ok, k, winv, s, tt, sh, c, inv, prim, S, T, shade, cosm)
        elif isinstance(p, Cylinder):
            e = R @ p.axis
            bc = R @ p.base + t
            e1, e2 = (R @ v for v in p.frame())
            de = ddx * e[0] + ddy * e[1] + e[2]
            dd = ddx * ddx + ddy * ddy + 1.0
            db = ddx * bc[0] + ddy * bc[1] + bc[2]
            be = bc @ e
            A = dd - de * de
            B = db - de * be
            C = bc @ bc - be * be - p.radius**2
            disc = B * B - A * C
            hit = (disc >= 0) & (A > 1e-12)
            sq = np.sqrt(np.where(hit, disc, 0.0))
            As = np.where(hit, A, 1.0)
            best_z = np.zeros_like(dd)
            for z in ((B - sq) / As, (B + sq) / As):  # near root first, then the inside wall
                hgt = z * de - be
                good = hit & (z > NEAR) & (hgt >= 0) & (hgt <= p.height) & (best_z == 0)
                best_z = np.where(good, z, best_z)
            ok = best_z > 0
            zs = np.where(ok, best_z, 1.0)
            winv = 1.0 / zs
            ok &= winv > inv[sub]
            if not ok.any():
                continue
            qx, qy, qz = zs * ddx - bc[0], zs * ddy - bc[1], zs - bc[2]
            hgt = qx * e[0] + qy * e[1] + qz * e[2]
            rx, ry, rz = qx - hgt * e[0], qy - hgt * e[1], qz - hgt * e[2]  # radial vector
            a1 = rx * e1[0] + ry * e1[1] + rz * e1[2]
            a2 = rx * e2[0] + ry * e2[1] + rz * e2[2]
            r = p.radius
            s = r * np.arctan2(a2, a1)
            ndl = np.abs(rx * light[0] + ry * light[1] + rz * light[2]) / r
            c = np.abs(rx * ddx + ry * ddy + rz) / (r * np.sqrt(dd))
            sh = scene.ambient + scene.diffuse * ndl
            _update(sub, ok, k, winv, s, hgt, sh, c, inv, prim, S, T, shade, cosm)
        else:  # pragma: no cover
            raise TypeError(f"unknown primitive {type(p).__name__}")

    depth = np.zeros((h, w))
    np.divide(1.0, inv, out=depth, where=inv > 0)
    return Hits(depth=depth, prim=prim, s=S, t=T, shade=shade, cos=cosm)


def _update(sub, ok, k, winv, s, t, sh, c, inv, prim, S, T, shade, cosm):
    """Write the new nearest hits (mask ``ok`` over the sub-window ``sub``) into the full maps."""
    np.copyto(inv[sub], winv, where=ok)
    np.copyto(prim[sub], np.int32(k), where=ok)
    np.copyto(S[sub], s, where=ok)
    np.copyto(T[sub], t, where=ok)
    np.copyto(shade[sub], sh, where=ok, casting="unsafe")
    np.copyto(cosm[sub], c, where=ok, casting="unsafe")


# ----------------------------------------------------------------------------- builders


def rect(origin, axis_u, axis_v, size, material: Material) -> Planar:
    return Planar(np.asarray(origin, float), np.asarray(axis_u, float), np.asarray(axis_v, float), tuple(size), material)


def box(center, size, materials, yaw: float = 0.0) -> list[Planar]:
    """An axis-aligned (then rotated by ``yaw`` about z) closed box of ``size = (sx, sy, sz)`` whose
    bottom face is centred at ``center``. ``materials``: one Material or a list of 6
    (+x, -x, +y, -y, top, bottom)."""
    if isinstance(materials, Material):
        materials = [materials] * 6
    c, s = np.cos(yaw), np.sin(yaw)
    X = np.array([c, s, 0.0])
    Y = np.array([-s, c, 0.0])
    Z = np.array([0.0, 0.0, 1.0])
    sx, sy, sz = size
    o = np.asarray(center, float) - 0.5 * sx * X - 0.5 * sy * Y  # bottom corner (-x, -y)
    faces = [
        rect(o + sx * X, Y, Z, (sy, sz), materials[0]),  # +x
        rect(o + sy * Y, -Y, Z, (sy, sz), materials[1]),  # -x
        rect(o + sx * X + sy * Y, -X, Z, (sx, sz), materials[2]),  # +y
        rect(o, X, Z, (sx, sz), materials[3]),  # -y
        rect(o + sz * Z, X, Y, (sx, sy), materials[4]),  # top
        rect(o + sy * Y, X, -Y, (sx, sy), materials[5]),  # bottom
    ]
    return faces


def stairs(start, direction_yaw: float, steps: int, width: float, tread: float, rise: float, materials) -> list[Planar]:
    """A flight of ``steps`` solid steps going up along ``yaw`` from ``start`` (bottom front centre)."""
    c, s = np.cos(direction_yaw), np.sin(direction_yaw)
    fwd = np.array([c, s, 0.0])
    prims = []
    for i in range(steps):
        centre = np.asarray(start, float) + fwd * (tread * (i + 0.5))
        # each step is a block from the ground to its tread height (hidden faces are harmless)
        prims += box(centre, (tread, width, rise * (i + 1)), materials, yaw=direction_yaw)
    return prims
