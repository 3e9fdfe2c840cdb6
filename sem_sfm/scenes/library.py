"""Named scenes shipped in ``sample_scenes/`` and the writer of a scene folder.

- ``demo``: a furnished, richly textured room (noise, blobs, bricks, planks, posters) with a cluster
  of boxes, stairs, a sphere and a pillar in the middle; 16 views around the cluster at varying
  distance, height and aim (:func:`_demo_views`). SIFT reconstructs it fully.
- ``hard``: a plain 16-view orbit (radius 4.2 m) in a room of plain paint, two-colour tiles,
  identical windows, bricks and checkerboards: low texture and strong repetition, where SIFT
  falls short.

:func:`write_scene` renders the views and writes ``images/``, ``gt/colmap_text/``, ``gt/depth/`` and
``gt/scene.json`` (layout in :mod:`sem_sfm.scenes.gt`). Everything is drawn from the seed, so the
same seed gives the same bytes on the same library versions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import SemSfmError
from .cameras import intrinsics, look_at, orbit
from .geometry import Cylinder, Material, Planar, Scene, Sphere, box, rect, stairs
from .gt import write_colmap_text, write_depth_png, write_image_png
from .render import CameraEffects, EffectsConfig, RenderConfig, render, sample_effects
from .textures import TextureBank

X = np.array([1.0, 0.0, 0.0])
Y = np.array([0.0, 1.0, 0.0])
Z = np.array([0.0, 0.0, 1.0])

# Mild per-view camera effects for the shipped scenes.
SHIPPED_EFFECTS = EffectsConfig(exposure=(0.85, 1.15), gamma=(0.9, 1.1), vignetting=(0.0, 0.25),
                                blur_sigma=(0.0, 0.5), noise_sigma=(0.0, 0.004))


def _room(sc: Scene, L: float, D: float, Hh: float, floor: Material, ceiling: Material, walls: list[Material]):
    x0, y0 = -L / 2, -D / 2
    sc.add(rect((x0, y0, 0), X, Y, (L, D), floor))
    sc.add(rect((x0, y0, Hh), X, Y, (L, D), ceiling))
    specs = [((x0, y0, 0), X, L), ((x0 + L, y0 + D, 0), -X, L), ((x0, y0 + D, 0), -Y, D), ((x0 + L, y0, 0), Y, D)]
    for (o, a, w), m in zip(specs, walls):
        sc.add(rect(o, a, Z, (w, Hh), m))
    return specs


def _poster(sc: Scene, wall, s: float, z: float, size, m: Material):
    o, a, _ = wall
    n_in = np.cross(Z, a)
    sc.add(rect(np.asarray(o) + s * a + z * Z + 0.01 * n_in, a, Z, size, m))


def demo_scene(rng: np.random.Generator) -> Scene:
    def tex(kind, tile, tint=None, texels=None):
        t = tint if tint is not None else tuple(float(x) for x in rng.uniform(0.8, 1.2, 3))
        key = (kind, int(rng.integers(0, 1000))) + ((texels,) if texels else ())
        return Material(key, tile, offset=(float(rng.random()), float(rng.random())), tint=t)

    sc = Scene(sky=None, light_dir=(0.4, 0.25, 1.0), ambient=0.5, diffuse=0.5, name="demo")
    # room surfaces carry one texture period each (no repetition), at 2048 texels (6 mm per texel)
    walls = _room(sc, 12.0, 10.0, 4.0, tex("leaves", 12.0, texels=2048), tex("noise", 12.0),
                  [tex("leaves", 12.0, texels=2048), tex("noise", 12.0, texels=2048),
                   tex("leaves", 12.0, texels=2048), tex("blobs", 12.0, texels=2048)])
    for w in walls:
        for k in range(3):
            _poster(sc, w, 1.0 + k * (w[2] - 2.5) / 3 + rng.uniform(0, 0.5), rng.uniform(1.0, 2.0),
                    (rng.uniform(0.8, 1.4), rng.uniform(0.7, 1.1)),
                    tex(str(rng.choice(["leaves", "noise", "planks", "bricks"])), 1.0))
    sc.add(box((0.0, 0.0, 0), (1.2, 0.9, 0.8), [tex("leaves", 1.2) for _ in range(6)], yaw=0.3))
    # one material per face: a box whose faces share one (same texture, same offset) shows the
    # same pattern on every face, and SIFT matches one face to another
    sc.add(box((0.1, 0.05, 0.8), (0.5, 0.5, 0.45), [tex("blobs", 0.8) for _ in range(6)], yaw=1.0))
    sc.add(box((-1.2, 0.8, 0), (0.7, 0.7, 1.2), [tex("planks", 1.0) for _ in range(6)], yaw=-0.2))
    sc.add(box((1.1, -0.9, 0), (0.7, 1.0, 0.6), [tex("bricks", 0.8) for _ in range(6)], yaw=0.8))
    sc.add(stairs(np.array([0.5, 1.0, 0]), 0.4, 4, 0.9, 0.3, 0.18, tex("noise", 1.2)))
    m = tex("leaves", 2 * np.pi * 0.4 / 2)
    sc.add(Sphere((-1.0, -0.8, 0.4), 0.4, m))
    sc.add(Cylinder((-0.1, -1.3, 0), Z, 0.22, 1.1, tex("blobs", 2 * np.pi * 0.22)))
    sc.add(Planar(np.array([-0.1, -1.3, 1.1]), X, Y, (0.22, 0.22), tex("noise", 0.5), disk=True))
    return sc


def hard_scene(rng: np.random.Generator) -> Scene:
    def tex(kind, tile, tint=(1.0, 1.0, 1.0)):
        return Material((kind, int(rng.integers(0, 1000))), tile, tint=tint)

    sc = Scene(sky=None, light_dir=(0.4, 0.25, 1.0), ambient=0.55, diffuse=0.45, name="hard")
    _room(sc, 12.0, 10.0, 4.0, tex("checker", 1.0), tex("plain", 4.0),
          [tex("plain", 4.0), tex("windows", 3.0), tex("plain", 4.0), tex("tiles", 1.5)])
    plain = tex("plain", 2.0)
    sc.add(box((0.0, 0.0, 0), (1.2, 0.9, 0.8), plain, yaw=0.3))
    sc.add(box((0.1, 0.05, 0.8), (0.5, 0.5, 0.45), tex("checker", 0.5), yaw=1.0))
    sc.add(box((-1.3, 0.9, 0), (0.8, 0.8, 1.3), tex("plain", 2.0), yaw=-0.2))
    sc.add(box((1.2, -1.1, 0), (0.7, 1.0, 0.6), tex("tiles", 0.6), yaw=0.8))
    sc.add(stairs(np.array([0.6, 1.2, 0]), 0.4, 4, 0.9, 0.3, 0.18, tex("plain", 2.0)))
    sc.add(Sphere((-1.1, -1.0, 0.45), 0.45, tex("plain", 2 * np.pi * 0.45)))
    sc.add(Cylinder((-0.2, -1.8, 0), Z, 0.25, 2.2, tex("plain", 2 * np.pi * 0.25)))
    return sc


def _orbit_views(rng, n=16, size=(640, 480), hfov=65.0, radius=4.2, height=1.6, pp_offset=(0.0, 0.0)):
    K = intrinsics(size, hfov, (pp_offset[0] * size[0], pp_offset[1] * size[1]))
    poses = orbit((0, 0, 0), radius, height, n, target=(0.0, 0.0, 0.6), rng=rng, jitter=0.08, height_wave=0.3)
    return [(f"view_{i:03d}.png", K, T) for i, T in enumerate(poses)]


def _demo_views(rng, n=16, size=(640, 480), hfov=65.0, radius=(3.0, 4.4), height=(1.2, 2.2),
                target_spread=(0.7, 0.7, 0.4), roll_deg=6.0, pp_offset=(0.0, 0.0)):
    """The demo's camera path: once around the object cluster, like an orbit, but with the distance
    to the centre, the height and the look-at point varying from view to view.

    A circle of cameras whose optical axes all meet in one point is a critical configuration for
    self-calibration: the focal length is barely constrained by the images. On the earlier plain
    orbit (radius 4.2 m, height 1.6 +- 0.3 m, all aimed at one point) COLMAP's mapper converged in
    2 of 12 seeds to a focal of 509-515 px instead of 502.3, with the poses of one side of the
    orbit 2-4 degrees off (AUC@5 57-65 instead of 97). Here the distance (``radius`` metres, two
    periods of a sine over the path), the height (``height`` metres, one period, another phase),
    the aim (the cluster centre plus uniform offsets up to ``target_spread`` metres in x, y, z) and
    the roll (up to ``roll_deg``) vary, so the views see the cluster and the walls at many depths
    with axes that do not meet. The height changes slowly: with two periods over 0.9-2.4 m the
    neighbours' changes of height and tilt cost SEM (shipped weights) a quarter of its correct
    matches (median per neighbour pair 581 instead of 783 within 3 px of the truth).

    ``pp_offset``: the principal point's offset from the image centre, as fractions of the width and height.
    """
    K = intrinsics(size, hfov, (pp_offset[0] * size[0], pp_offset[1] * size[1]))
    u = np.arange(n) / n  # position along the path, one turn
    a = 2 * np.pi * (u + rng.uniform(-0.15, 0.15, n) / n)  # azimuth, jittered by +-15% of a step

    def wave(lo_hi, periods):  # from lo to hi and back ``periods`` times over the path, random phase
        return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * (0.5 + 0.5 * np.sin(2 * np.pi * periods * u
                                                                       + rng.uniform(0, 2 * np.pi)))

    r, h = wave(radius, 2), wave(height, 1)
    views = []
    for i in range(n):
        eye = np.array([r[i] * np.cos(a[i]), r[i] * np.sin(a[i]), h[i]])
        target = np.array([0.0, 0.0, 0.6]) + rng.uniform(-1, 1, 3) * np.asarray(target_spread)
        T = look_at(eye, target, roll=np.radians(rng.uniform(-roll_deg, roll_deg)))
        views.append((f"view_{i:03d}.png", K, T))
    return views


SCENES = {
    "demo": {"build": demo_scene, "views": _demo_views, "seed": 2024,
             "about": "textured room, object cluster, 16 views around it at varying distance, height and aim"},
    "hard": {"build": hard_scene, "views": _orbit_views, "seed": 2025,
             "about": "plain, tiled, checkered and repetitive surfaces, 16-view orbit"},
}


def write_scene(name: str, output_path: str | Path, seed: int | None = None, size: tuple[int, int] = (640, 480),
                n_views: int = 16, overwrite: bool = False, effects: EffectsConfig = SHIPPED_EFFECTS,
                only: list[int] | None = None, pp_offset: tuple[float, float] = (0.0, 0.0)) -> Path:
    """Render the named scene into ``output_path`` (see module docstring); returns ``output_path``.

    ``pp_offset``: the principal point off the image centre by these fractions of the width and height (real
    cameras' are; sem-sfm and COLMAP keep it at the centre). The default (0, 0) renders the scenes as shipped.

    ``only``: render just these view indexes (the model and scene.json still list every view, and
    the rendered files are byte-identical to a full run): for quick regeneration checks.
    """
    from tqdm import tqdm

    if name not in SCENES:
        raise SemSfmError(f"unknown scene {name!r} (known: {', '.join(SCENES)})")
    out = Path(output_path)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise SemSfmError(f"{out} exists and is not empty: pass overwrite=True (--overwrite) to replace it")
    spec = SCENES[name]
    seed = spec["seed"] if seed is None else int(seed)
    rng = np.random.default_rng(seed)
    scene = spec["build"](rng)
    views = spec["views"](rng, n=n_views, size=size, pp_offset=tuple(float(v) for v in pp_offset))
    bank = TextureBank(size=1024, cache=64)
    conf = RenderConfig()
    records = []
    for old in (out / "images").glob("*.png") if out.exists() else []:
        old.unlink()
    for old in (out / "gt" / "depth").glob("*.png") if out.exists() else []:
        old.unlink()
    for i, (vname, K, T) in enumerate(tqdm(views, desc=f"render {name}", unit="view")):
        fx = sample_effects(rng, effects) if effects is not None else CameraEffects.none()
        records.append({"name": vname, "K": K, "size": size, "cam_from_world": T})
        if only is not None and i not in only:
            continue
        img, depth = render(scene, bank, K, T, size, fx, conf)
        write_image_png(out / "images" / vname, img)
        write_depth_png(out / "gt" / "depth" / (Path(vname).stem + ".png"), depth)
    write_colmap_text(out / "gt" / "colmap_text", records)
    meta = {
        "scene": name, "seed": seed, "size": list(size), "n_views": n_views, "about": spec["about"],
        "depth": "gt/depth/<stem>.png: uint16 z-depth in millimetres, 0 = no surface",
        "pixel_convention": "gt/colmap_text is a COLMAP model (pixel-corner origin); "
                            "sem_sfm.scenes.read_scene_gt returns K with the pixel-centre origin",
        "texture_size": 1024,
    }
    if any(pp_offset):
        meta["pp_offset"] = [float(v) for v in pp_offset]
    (out / "gt" / "scene.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return out
