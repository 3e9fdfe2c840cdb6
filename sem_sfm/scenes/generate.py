"""Random scene generators for training: rooms, streets with facades, object clusters.

Each generator takes a ``numpy.random.Generator`` and returns a :class:`Layout`: the :class:`Scene`
plus where cameras may stand (``eye_lo``/``eye_hi``, a box in the world, or a ring for object
clusters) and where they may look (``target_lo``/``target_hi``). Everything is drawn from the
generator, so a seed fixes the scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Cylinder, Material, Planar, Scene, Sphere, box, rect, stairs

SCENE_KINDS = ("room", "street", "objects")

X = np.array([1.0, 0.0, 0.0])
Y = np.array([0.0, 1.0, 0.0])
Z = np.array([0.0, 0.0, 1.0])


@dataclass
class Layout:
    scene: Scene
    eye_lo: np.ndarray  # (3,) camera positions: box corner (or ring: rmin, -, zmin for kind "objects")
    eye_hi: np.ndarray  # (3,)
    target_lo: np.ndarray  # (3,) look-at points: box
    target_hi: np.ndarray  # (3,)
    ring_center: np.ndarray | None = None  # "objects": eyes on a ring around this point

    def sample_eye(self, rng: np.random.Generator) -> np.ndarray:
        if self.ring_center is None:
            return rng.uniform(self.eye_lo, self.eye_hi)
        r = rng.uniform(self.eye_lo[0], self.eye_hi[0])
        a = rng.uniform(0, 2 * np.pi)
        z = rng.uniform(self.eye_lo[2], self.eye_hi[2])
        return self.ring_center + np.array([r * np.cos(a), r * np.sin(a), z])

    def sample_target(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.target_lo, self.target_hi)


class MaterialPicker:
    """Random materials: texture kind by weight, one of ``variants`` textures of that kind, random tile
    size, rotation, offset and tint."""

    def __init__(self, rng: np.random.Generator, variants: int = 24, photo_share: float = 0.0):
        self.rng = rng
        self.variants = variants
        self.photo_share = photo_share

    def __call__(self, kinds: dict[str, float], tile=(0.5, 3.0), rotate: bool = True, tint: float = 0.25) -> Material:
        rng = self.rng
        if self.photo_share > 0 and rng.random() < self.photo_share:
            kind = "photo"
            index = int(rng.integers(0, 1 << 20))
        else:
            names = list(kinds)
            p = np.asarray([kinds[k] for k in names], float)
            kind = names[int(rng.choice(len(names), p=p / p.sum()))]
            index = int(rng.integers(0, self.variants))
        return Material(
            texture=(kind, index),
            tile_m=float(np.exp(rng.uniform(np.log(tile[0]), np.log(tile[1])))),
            angle=float(rng.uniform(0, 2 * np.pi)) if rotate and rng.random() < 0.3 else 0.0,
            offset=(float(rng.random()), float(rng.random())),
            tint=tuple(float(x) for x in np.clip(1.0 + rng.uniform(-tint, tint, 3), 0.3, 1.4)),
        )


ANY = {"noise": 2, "leaves": 2, "blobs": 1.5, "bricks": 1, "tiles": 1, "windows": 0.5, "checker": 0.3, "plain": 1, "planks": 1}
FLOOR = {"tiles": 2, "planks": 2, "noise": 2, "leaves": 1, "blobs": 1, "checker": 0.5, "plain": 0.5}
WALL = {"noise": 2, "leaves": 1.5, "plain": 2, "bricks": 1.5, "blobs": 1, "tiles": 0.5, "planks": 0.5}
FACADE = {"windows": 3, "bricks": 2, "noise": 1, "plain": 1, "tiles": 0.5}
OBJECT = {"noise": 2, "leaves": 2, "blobs": 1.5, "planks": 1, "checker": 0.5, "tiles": 0.5, "bricks": 0.5}


def _furniture(rng, pick, lo, hi, n, max_size=1.5) -> list:
    prims = []
    for _ in range(n):
        sx, sy = rng.uniform(0.3, max_size, 2)
        sz = rng.uniform(0.3, max_size)
        c = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), 0.0])
        mats = pick(OBJECT, tile=(0.3, 1.5)) if rng.random() < 0.5 else [pick(OBJECT, tile=(0.3, 1.5)) for _ in range(6)]
        prims += box(c, (sx, sy, sz), mats, yaw=float(rng.uniform(0, np.pi)))
        if rng.random() < 0.3:  # something on top
            s2 = rng.uniform(0.15, 0.5, 3)
            prims += box(c + np.array([0, 0, sz]), tuple(s2), pick(OBJECT, tile=(0.2, 1.0)), yaw=float(rng.uniform(0, np.pi)))
    return prims


def _round_things(rng, pick, lo, hi, n_sph, n_cyl, ceiling=None) -> list:
    prims = []
    for _ in range(n_sph):
        r = rng.uniform(0.2, 0.8)
        c = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), r + rng.uniform(0, 0.8)])
        m = pick(OBJECT, tile=(0.3, 1.5))
        m.tile_m = 2 * np.pi * r / max(1, round(2 * np.pi * r / m.tile_m))  # seamless around the sphere
        prims.append(Sphere(c, float(r), m))
    for _ in range(n_cyl):
        r = rng.uniform(0.1, 0.5)
        h = ceiling if (ceiling is not None and rng.random() < 0.5) else rng.uniform(0.5, 2.5)
        b = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), 0.0])
        m = pick(OBJECT, tile=(0.3, 1.5))
        m.tile_m = 2 * np.pi * r / max(1, round(2 * np.pi * r / m.tile_m))
        m.angle = 0.0
        prims.append(Cylinder(b, Z, float(r), float(h), m))
        if ceiling is None or h < ceiling:
            prims.append(Planar(b + h * Z, X, Y, (float(r), float(r)), pick(OBJECT, tile=(0.3, 1.0)), disk=True))
    return prims


def make_room(rng: np.random.Generator, pick: MaterialPicker) -> Layout:
    """A closed room (floor, ceiling, four walls) with posters, furniture boxes, stairs, spheres, pillars."""
    L, D, Hh = rng.uniform(5, 12), rng.uniform(4, 10), rng.uniform(2.5, 4.0)
    sc = Scene(sky=None, light_dir=tuple(rng.normal(0, 1, 3) * [1, 1, 0.3] + [0, 0, 1]),
               ambient=float(rng.uniform(0.35, 0.6)), name="room")
    sc.diffuse = 1.0 - sc.ambient
    x0, y0 = -L / 2, -D / 2
    sc.add(rect((x0, y0, 0), X, Y, (L, D), pick(FLOOR, tile=(0.6, 3.0))))
    sc.add(rect((x0, y0, Hh), X, Y, (L, D), pick({"plain": 3, "tiles": 1, "noise": 1}, tile=(1.0, 4.0))))
    walls = [((x0, y0, 0), X, (L,)), ((x0 + L, y0 + D, 0), -X, (L,)), ((x0, y0 + D, 0), -Y, (D,)), ((x0 + L, y0, 0), Y, (D,))]
    same = rng.random() < 0.4
    wall_mat = pick(WALL, tile=(0.8, 4.0))
    for o, a, (w,) in walls:
        m = wall_mat if same else pick(WALL, tile=(0.8, 4.0))
        sc.add(rect(o, a, Z, (w, Hh), m))
        for _ in range(int(rng.integers(0, 3))):  # posters 1 cm off the wall
            pw, ph = rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.2)
            s = rng.uniform(0, max(0.01, w - pw))
            zt = rng.uniform(0.8, max(0.81, Hh - ph - 0.1))
            normal_in = np.cross(Z, a)
            po = np.asarray(o) + s * a + zt * Z + 0.01 * normal_in
            sc.add(rect(po, a, Z, (pw, ph), pick(ANY, tile=(pw, pw * 2), rotate=False)))
    lo = np.array([x0 + 0.5, y0 + 0.5]); hi = np.array([x0 + L - 0.5, y0 + D - 0.5])
    sc.add(_furniture(rng, pick, lo, hi, int(rng.integers(1, 7))))
    if rng.random() < 0.35:
        yaw = float(rng.choice([0, np.pi / 2, np.pi, -np.pi / 2]))
        start = np.array([rng.uniform(lo[0], hi[0]) * 0.5, rng.uniform(lo[1], hi[1]) * 0.5, 0])
        sc.add(stairs(start, yaw, int(rng.integers(3, 8)), rng.uniform(0.8, 1.6), 0.3, rng.uniform(0.15, 0.2),
                      pick(OBJECT, tile=(0.5, 2.0))))
    sc.add(_round_things(rng, pick, lo, hi, int(rng.integers(0, 3)), int(rng.integers(0, 3)), ceiling=Hh))
    m = 0.4
    return Layout(sc, np.array([x0 + m, y0 + m, 1.0]), np.array([x0 + L - m, y0 + D - m, min(2.0, Hh - 0.3)]),
                  np.array([x0, y0, 0.0]), np.array([x0 + L, y0 + D, Hh]))


def make_street(rng: np.random.Generator, pick: MaterialPicker) -> Layout:
    """A street along x between two rows of buildings with facades, with boxes, poles, a sphere; sky."""
    half = rng.uniform(4, 9)
    length = rng.uniform(40, 70)
    sc = Scene(light_dir=tuple(rng.normal(0, 1, 3) * [1, 1, 0.2] + [0, 0, 1]), ambient=float(rng.uniform(0.35, 0.55)),
               name="street")
    sc.diffuse = 1.0 - sc.ambient
    sc.add(rect((-length / 2 - 20, -half - 30, 0), X, Y, (length + 40, 2 * half + 60), pick(FLOOR, tile=(1.0, 5.0))))
    for side in (-1, 1):
        x = -length / 2
        while x < length / 2:
            w = rng.uniform(6, 16)
            d = rng.uniform(8, 14)
            hgt = rng.uniform(5, 22)
            setback = rng.uniform(0, 2)
            c = np.array([x + w / 2, side * (half + setback + d / 2), 0.0])
            fac = pick(FACADE, tile=(2.0, 8.0), rotate=False, tint=0.35)
            mats = [fac] * 4 + [pick({"plain": 1, "noise": 1}, tile=(2, 8)), fac]
            sc.add(box(c, (w, d, hgt), mats))
            x += w + rng.uniform(0, 3)
    lo = np.array([-length / 2 + 2, -half + 1]); hi = np.array([length / 2 - 2, half - 1])
    sc.add(_furniture(rng, pick, lo, hi, int(rng.integers(2, 8)), max_size=2.5))
    sc.add(_round_things(rng, pick, lo, hi, int(rng.integers(0, 2)), int(rng.integers(0, 5))))
    return Layout(sc, np.array([-length / 2 + 3, -half + 0.8, 1.2]), np.array([length / 2 - 3, half - 0.8, 4.0]),
                  np.array([-length / 2, -half - 2, 0.0]), np.array([length / 2, half + 2, 10.0]))


def make_objects(rng: np.random.Generator, pick: MaterialPicker) -> Layout:
    """A cluster of boxes, stairs, spheres and cylinders on textured ground, backdrop walls, cameras on a ring."""
    sc = Scene(light_dir=tuple(rng.normal(0, 1, 3) * [1, 1, 0.3] + [0, 0, 1]), ambient=float(rng.uniform(0.35, 0.6)),
               name="objects")
    sc.diffuse = 1.0 - sc.ambient
    R = rng.uniform(2.0, 4.0)
    sc.add(rect((-40, -40, 0), X, Y, (80, 80), pick(FLOOR, tile=(0.8, 4.0))))
    for k in range(int(rng.integers(0, 4))):  # backdrop walls far away
        a = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(10, 18)
        n = np.array([np.cos(a), np.sin(a), 0])
        u = np.cross(Z, n)
        w = rng.uniform(10, 25)
        sc.add(rect(dist * n - w / 2 * u, u, Z, (w, rng.uniform(3, 8)), pick(WALL | FACADE, tile=(1.5, 6.0))))
    lo, hi = np.array([-R, -R]), np.array([R, R])
    sc.add(_furniture(rng, pick, lo, hi, int(rng.integers(3, 9)), max_size=1.8))
    if rng.random() < 0.5:
        sc.add(stairs(np.array([rng.uniform(-R, R) * 0.5, rng.uniform(-R, R) * 0.5, 0]), float(rng.uniform(0, 2 * np.pi)),
                      int(rng.integers(3, 7)), rng.uniform(0.8, 1.5), 0.3, 0.18, pick(OBJECT, tile=(0.5, 2.0))))
    sc.add(_round_things(rng, pick, lo, hi, int(rng.integers(1, 3)), int(rng.integers(0, 3))))
    return Layout(sc, np.array([R + 2.0, 0, 0.6]), np.array([R + 8.0, 0, 4.0]),
                  np.array([-R, -R, 0.0]), np.array([R, R, 1.5]), ring_center=np.zeros(3))


GENERATORS = {"room": make_room, "street": make_street, "objects": make_objects}


def make_scene(kind: str, rng: np.random.Generator, variants: int = 24, photo_share: float = 0.0) -> Layout:
    if kind not in GENERATORS:
        raise ValueError(f"unknown scene kind {kind!r} (known: {', '.join(GENERATORS)})")
    return GENERATORS[kind](rng, MaterialPicker(rng, variants, photo_share))
