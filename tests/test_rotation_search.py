"""Rotation search, upsampling and the fine-std filter of ``sem-sfm match`` (sem_sfm.match).

The rotation tests use the shipped weights (``sem_sfm/weights/default.pt``) on a textured pair with a known
shift: upside down, SEM (not rotation-invariant) mismatches; with ``rotation_search`` it picks the 180-degree
turn and its matches, mapped back into the stored frame of the rotated file, follow the true shift.
"""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sem_sfm import h5io  # noqa: E402
from sem_sfm.images import resized_size  # noqa: E402
from sem_sfm.match import (  # noqa: E402
    MatchConfig,
    filter_matches,
    find_default_checkpoint,
    forward_best_rotation,
    rotate_image,
    run_match,
    unrotate_points,
)
from sem_sfm.pairs import write_pairs  # noqa: E402

W, H = 320, 240
SHIFT = np.array([10.0, 6.0])  # image 1 pixel = image 0 pixel - SHIFT


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur((rng.random((H + 60, W + 60)) * 255).astype(np.float32), (0, 0), 2.5)
    big = (big - big.min()) / (big.max() - big.min()) * 255
    return big.astype(np.uint8)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_unrotate_points_lands_on_the_same_pixels(k):
    rng = np.random.default_rng(k)
    img = rng.integers(0, 255, (7, 11), dtype=np.uint8)  # H=7, W=11: not square
    rot = rotate_image(img, k)
    assert np.array_equal(rot, np.rot90(img, k))
    assert torch.equal(rotate_image(torch.from_numpy(img), k), torch.from_numpy(np.ascontiguousarray(rot)))
    ys, xs = np.mgrid[0 : rot.shape[0], 0 : rot.shape[1]]
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    back = unrotate_points(pts, k, (img.shape[1], img.shape[0])).round().astype(int)
    assert np.array_equal(img[back[:, 1], back[:, 0]], rot[ys.ravel(), xs.ravel()])


def test_forward_best_rotation_keeps_the_most_confident_turn():
    im0 = torch.zeros(1, 1, 4, 6)
    im1 = torch.arange(24, dtype=torch.float32).view(1, 1, 4, 6)
    seen = []

    def forward(a, b):
        k = next(k for k in range(4) if torch.equal(b, rotate_image(im1, k)))
        seen.append(k)
        conf = torch.tensor([0.9, 0.9]) if k == 3 else torch.tensor([0.5])
        return {"confidence": conf, "keypoints1": torch.tensor([[1.0, 2.0]] * len(conf))}

    out, k = forward_best_rotation(forward, im0, im1)
    assert seen == [0, 1, 2, 3] and k == 3
    # (1, 2) in the image turned 3 quarters is (y, H-1-x) = (2, 2) in im1 (W=6, H=4)
    assert np.allclose(out["keypoints1"].numpy(), [[2.0, 2.0], [2.0, 2.0]])


def test_forward_best_rotation_compares_small_then_matches_full_size():
    """``search_size``: the four turns are compared on shrunk copies, the winner is matched once at full size."""
    im0 = torch.rand(1, 1, 48, 64)
    im1 = torch.rand(1, 1, 48, 64)
    shapes = []

    def forward(a, b):
        shapes.append((tuple(a.shape[-2:]), tuple(b.shape[-2:])))
        score = 2.0 if b.shape[-2] > b.shape[-1] and b.shape[-1] == 24 else 1.0  # wins turned (1 or 3), shrunk
        if b.shape[-2:] == (64, 48):  # a full-size turned pass
            score = 5.0
        return {"confidence": torch.tensor([score]), "keypoints1": torch.tensor([[1.0, 2.0]])}

    out, k = forward_best_rotation(forward, im0, im1, search_size=32)
    assert k == 1  # the first of the two shrunk winners
    assert shapes[:4] == [((24, 32), (24, 32)), ((24, 32), (32, 24)), ((24, 32), (24, 32)), ((24, 32), (32, 24))]
    assert shapes[4:] == [((48, 64), (64, 48))]  # one full-size pass of the chosen turn
    assert float(out["confidence"][0]) == 5.0
    shapes.clear()
    forward_best_rotation(forward, im0, im1, search_size=64)  # already that small: the old four full-size passes
    assert len(shapes) == 4 and all(a == (48, 64) for a, _ in shapes)


def test_resized_size_upsamples_only_when_asked():
    assert resized_size(320, 240, 640) == (320, 240)
    assert resized_size(320, 240, 640, upsample=True) == (640, 480)
    assert resized_size(1280, 960, 640, upsample=True) == (640, 480)
    assert resized_size(320, 240, 0, upsample=True) == (320, 240)


def test_filter_matches_applies_each_filter():
    """Confidence, fine std and constant patch each drop exactly their own match; 0 turns a filter off."""
    img = _texture()[:H, :W].astype(np.float32) / 255
    img[:40, :40] = 0.5  # a constant patch around (10, 10)
    kp = np.array([[100.0, 100.0], [150.0, 120.0], [200.0, 90.0], [10.0, 10.0]], np.float32)
    confidence = np.array([0.9, 0.01, 0.9, 0.9], np.float32)
    std = np.array([0.5, 0.5, 1.5, 0.5], np.float32)
    conf = MatchConfig(min_confidence=0.05, max_fine_std=0.8, min_cell_std=0.5)
    assert filter_matches(img, img, kp, kp, confidence, std, conf).tolist() == [True, False, False, False]
    off = MatchConfig(min_confidence=0.0, max_fine_std=0.0, min_cell_std=0.0)
    assert filter_matches(img, img, kp, kp, confidence, std, off).all()


needs_weights = pytest.mark.skipif(find_default_checkpoint() is None, reason="no shipped weights")


@pytest.fixture(scope="module")
def rotated_pair(tmp_path_factory):
    """v0 and v1 = v0 shifted by SHIFT, v1 stored upside down."""
    root = tmp_path_factory.mktemp("rot")
    tex = _texture()
    x0, y0 = 30, 30
    v0 = tex[y0 : y0 + H, x0 : x0 + W]
    v1 = tex[y0 + int(SHIFT[1]) : y0 + int(SHIFT[1]) + H, x0 + int(SHIFT[0]) : x0 + int(SHIFT[0]) + W]
    cv2.imwrite(str(root / "v0.png"), v0)
    cv2.imwrite(str(root / "v1.png"), np.rot90(v1, 2))
    write_pairs(root / "pairs.txt", [("v0.png", "v1.png")])
    return root


def _match(root, out, **kw):
    conf = MatchConfig(resize_max=320, device="cpu", num_threads=1, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run_match(root, root / "pairs.txt", out, conf, progress=False)
    k0, k1, _ = h5io.read_raw_matches(out, "v0.png", "v1.png")
    # expected point in the stored (upside-down) v1: v0 point minus the shift, then turned by 180 degrees
    exp = np.stack([W - 1 - (k0[:, 0] - SHIFT[0]), H - 1 - (k0[:, 1] - SHIFT[1])], 1)
    err = np.linalg.norm(k1 - exp, axis=1)
    return k0, err, json.loads(out.with_suffix(".json").read_text())


@needs_weights
def test_rotation_search_matches_an_upside_down_view(rotated_pair, tmp_path):
    k0, err, info = _match(rotated_pair, tmp_path / "rot.h5", rotation_search=True)
    assert info["rotations_chosen_this_run"] == {"180": 1}
    assert len(k0) > 100
    assert np.median(err) < 1.5 and np.mean(err < 3) > 0.8
    k0n, errn, _ = _match(rotated_pair, tmp_path / "plain.h5", exit_confident=0)
    assert len(k0n) > 0 and np.mean(errn < 3) < 0.2  # without the search (and the early exit) SEM mismatches it
    k0e, _, info_e = _match(rotated_pair, tmp_path / "exit.h5")
    # by default M_0 of the upside-down pair is too weak to go on: the pair ends there, without wrong matches
    assert len(k0e) == 0 and info_e["fallbacks_this_run"]["early_exit"] == 1


@needs_weights
def test_small_rotation_search_gives_the_full_size_search_matches(rotated_pair, tmp_path):
    """Comparing the turns at half size picks the same turn, and the matches are those of the full-size pass."""
    k0, err, info = _match(rotated_pair, tmp_path / "half.h5", rotation_search=True, rotation_search_size=160)
    assert info["rotations_chosen_this_run"] == {"180": 1}
    k0f, errf, _ = _match(rotated_pair, tmp_path / "full.h5", rotation_search=True, rotation_search_size=0)
    assert np.array_equal(k0, k0f) and np.allclose(err, errf)
    assert np.median(err) < 1.5


@needs_weights
def test_upsampling_and_fine_std_filter(rotated_pair, tmp_path):
    """Upsampled 2x, image 0's points sit on a 4-px grid of the original; a stricter fine-std filter keeps a
    subset; both stay on the true shift."""
    root = tmp_path / "up"
    root.mkdir()
    v0 = cv2.imread(str(rotated_pair / "v0.png"), cv2.IMREAD_GRAYSCALE)
    v1 = np.rot90(cv2.imread(str(rotated_pair / "v1.png"), cv2.IMREAD_GRAYSCALE), 2)
    small = [cv2.resize(v, (W // 2, H // 2), interpolation=cv2.INTER_AREA) for v in (v0, v1)]
    for n, v in zip(("v0.png", "v1.png"), small):
        cv2.imwrite(str(root / n), v)
    write_pairs(root / "pairs.txt", [("v0.png", "v1.png")])

    def run(name, **kw):
        out = root / name
        run_match(root, root / "pairs.txt", out, MatchConfig(resize_max=320, device="cpu", num_threads=1, **kw),
                  progress=False)
        k0, k1, _ = h5io.read_raw_matches(out, "v0.png", "v1.png")
        return k0, np.linalg.norm(k1 - (k0 - SHIFT / 2), axis=1)

    k0, err = run("up.h5", upsample=True)
    assert len(k0) > 100
    # SEM's cell centres 8*c (upsampled pixels) are (8c + 0.5) / 2 - 0.5 = 4c - 0.25 original pixels
    assert np.allclose((k0 + 0.25) % 4, 0, atol=1e-4)
    assert np.median(err) < 1.0
    k0s, errs = run("sharp.h5", upsample=True, max_fine_std=0.6)
    assert 0 < len(k0s) < len(k0)
    assert np.median(errs) <= np.median(err) + 0.05
