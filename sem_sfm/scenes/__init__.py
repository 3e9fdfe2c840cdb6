"""Rendered scenes with exact ground truth: a numpy/OpenCV ray caster, procedural textures, camera
paths, occlusion-aware correspondences, COLMAP-readable ground truth, and a training pair sampler.

Quick tour::

    from sem_sfm.scenes import sample_pair, correspond
    pair = sample_pair(1_000_123, size=(640, 480), overlap=(0.2, 0.6))
    # pair["image0"] (480, 640, 3) uint8, pair["depth0"] (480, 640) float32, K0, K1, T_0to1 (cam1_from_cam0)
    pts1, valid = correspond(pts0, pair["depth0"], pair["depth1"], pair["K0"], pair["K1"], pair["T_0to1"])

Conventions (see :mod:`sem_sfm.scenes.geometry`): world z up, metres; cameras COLMAP-style
(x right, y down, z forward, ``cam_from_world``); pixel-centre origin for every pixel coordinate
and K in memory; z-depth with 0 = no surface. Written COLMAP models add 0.5 to the principal point.

Modules: ``textures`` (procedural/photo textures, mip-maps), ``geometry`` (primitives, ray casting),
``render`` (shading, camera effects), ``cameras`` (intrinsics, orbit / walk / wide-baseline paths),
``generate`` (random rooms, streets, object clusters), ``sampler`` (training pairs, seed splits),
``gt`` (correspondences, COLMAP text + depth on disk), ``library`` (the shipped ``demo``/``hard`` scenes).
"""

from .cameras import camera_center, intrinsics, look_at, orbit, random_intrinsics, random_wide_baseline, walk
from .geometry import Cylinder, Material, Planar, Scene, Sphere, box, raycast, rect, stairs
from .gt import correspond, dense_correspondence, read_scene_gt, relative_pose, write_colmap_text
from .render import CameraEffects, EffectsConfig, RenderConfig, render, render_depth, sample_effects
from .sampler import SPLITS, SamplerConfig, pair_overlap, sample_pair, split_of, split_seeds
from .textures import KINDS, Texture, TextureBank, make_texture

__all__ = [
    "CameraEffects", "Cylinder", "EffectsConfig", "KINDS", "Material", "Planar", "RenderConfig", "SPLITS",
    "SamplerConfig", "Scene", "Sphere", "Texture", "TextureBank", "box", "camera_center", "correspond",
    "dense_correspondence", "intrinsics", "look_at", "make_texture", "orbit", "pair_overlap", "random_intrinsics",
    "random_wide_baseline", "raycast", "read_scene_gt", "rect", "relative_pose", "render", "render_depth",
    "sample_effects", "sample_pair", "split_of", "split_seeds", "stairs", "walk", "write_colmap_text",
]
