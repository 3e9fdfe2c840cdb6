"""Masks (COLMAP's convention: ``MASK_PATH/<image name>.png``, zero = ignore, the image's size).

On a rendered pair of ``sample_scenes/demo`` the masks hide one object: every pixel whose
ground-truth 3D point (depth + pose) lies within 1 m of the point the first camera looks at,
in both views. SEM's kept matches must have no endpoint on it, on either side, while the rest
of the pair keeps its matches; the masked result is exactly the unmasked one without those.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sem_sfm import h5io  # noqa: E402
from sem_sfm.errors import SemSfmError  # noqa: E402
from sem_sfm.images import MaskSet, mask_file, mask_identity, points_in_mask, read_mask  # noqa: E402
from sem_sfm.match import MatchConfig, run_match  # noqa: E402
from sem_sfm.pairs import write_pairs  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "sample_scenes" / "demo"
PAIR = ("view_000.png", "view_001.png")
RADIUS = 1.0  # metres around the looked-at point: about 9 % / 7 % of the two views


def _pixel_keep(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Independent of sem_sfm: the pixel holding each pixel-centre point, looked up in ``mask``."""
    x = np.clip(np.floor(pts[:, 0] + 0.5).astype(int), 0, mask.shape[1] - 1)
    y = np.clip(np.floor(pts[:, 1] + 0.5).astype(int), 0, mask.shape[0] - 1)
    return mask[y, x]


def _world_points(g: dict) -> tuple[np.ndarray, np.ndarray]:
    w, h = g["size"]
    ys, xs = np.mgrid[0:h, 0:w]
    rays = np.linalg.solve(g["K"], np.stack([xs.ravel(), ys.ravel(), np.ones(w * h)])).T
    Xc = rays * g["depth"].ravel()[:, None]
    R, t = g["cam_from_world"][:3, :3], g["cam_from_world"][:3, 3]
    return ((Xc - t) @ R).reshape(h, w, 3), g["depth"] > 0


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The pair's images, object masks (uint8, 0 on the object) and SEM's unmasked matches."""
    from sem_sfm.scenes.gt import read_scene_gt

    if not (DEMO / "gt" / "depth" / "view_000.png").is_file():
        pytest.skip("sample_scenes/demo is not there")
    gt = read_scene_gt(DEMO)
    root = tmp_path_factory.mktemp("masks")
    images = root / "images"
    images.mkdir()
    for n in PAIR:
        (images / n).write_bytes((DEMO / "images" / n).read_bytes())
    X0, ok0 = _world_points(gt[PAIR[0]])
    h0, w0 = ok0.shape
    centre = X0[h0 // 2, w0 // 2]
    masks = root / "masks"
    masks.mkdir()
    keep = {}
    for n in PAIR:
        X, ok = _world_points(gt[n])
        on_object = ok & (np.linalg.norm(X - centre, axis=2) < RADIUS)
        keep[n] = ~on_object
        assert cv2.imwrite(str(masks / f"{n}.png"), np.where(on_object, 0, 255).astype(np.uint8))
    pairs = root / "pairs.txt"
    write_pairs(pairs, [PAIR])
    plain = _match(images, pairs, root / "plain" / "matches_raw.h5")
    return {"root": root, "images": images, "masks": masks, "keep": keep, "pairs": pairs, "plain": plain}


def _conf():
    return MatchConfig(resize_max=320, device="cpu", num_threads=1)


def _match(images, pairs, out, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # random-weights warning where no weights are shipped
        run_match(images, pairs, out, _conf(), progress=False, **kw)
    return h5io.read_raw_matches(out, *PAIR)


def test_masked_object_loses_every_match_and_nothing_else(scene, tmp_path):
    k0, k1, sc = scene["plain"]
    keep0, keep1 = scene["keep"][PAIR[0]], scene["keep"][PAIR[1]]
    on = _pixel_keep(keep0, k0) & _pixel_keep(keep1, k1)
    # the object carries matches without masks (else the test would prove nothing), and so does the rest
    assert (~_pixel_keep(keep0, k0)).sum() >= 20 and (~_pixel_keep(keep1, k1)).sum() >= 20
    assert on.sum() >= 100

    out = tmp_path / "masked.h5"
    m0, m1, ms = _match(scene["images"], scene["pairs"], out, mask_path=scene["masks"])
    assert _pixel_keep(keep0, m0).all() and _pixel_keep(keep1, m1).all()  # nothing on the object, either side
    # exactly the unmasked matches without those on the object (the masks change nothing else)
    np.testing.assert_array_equal(m0, k0[on])
    np.testing.assert_array_equal(m1, k1[on])
    np.testing.assert_array_equal(ms, sc[on])
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["matches_dropped_by_masks_this_run"] == int((~on).sum())
    rec = h5io.read_attrs(out)["config"]
    assert rec["masks"] == mask_identity(scene["masks"], PAIR) and rec["masks"]["num_masks"] == 2

    # the same masks again: cached; other masks: recomputed (their identity is in the file's record)
    _match(scene["images"], scene["pairs"], out, mask_path=scene["masks"])
    assert json.loads(out.with_suffix(".json").read_text())["seconds_this_run"] == info["seconds_this_run"]
    other = tmp_path / "other_masks"
    other.mkdir()
    (other / f"{PAIR[0]}.png").write_bytes((scene["masks"] / f"{PAIR[0]}.png").read_bytes())  # image 1: no mask
    o0, o1, _ = _match(scene["images"], scene["pairs"], out, mask_path=other)
    only0 = _pixel_keep(keep0, k0)
    np.testing.assert_array_equal(o0, k0[only0])
    np.testing.assert_array_equal(o1, k1[only0])
    assert len(o0) > len(m0)
    # a mask folder without any mask file is the same as no masks: the unmasked file's record
    empty = tmp_path / "no_masks"
    empty.mkdir()
    assert mask_identity(empty, PAIR) is None


def test_tracks_see_no_masked_endpoint(scene, tmp_path):
    """Through ``reconstruct``'s given-matches path: the masked copy feeds the tracks stage."""
    from sem_sfm.match import mask_raw_matches
    from sem_sfm.tracks import run_tracks

    raw = scene["root"] / "plain" / "matches_raw.h5"
    masked = mask_raw_matches(raw, tmp_path / "masked.h5", scene["masks"], scene["images"])
    run_tracks(masked, tmp_path / "tracks", pairs=[PAIR])
    for n in PAIR:
        kp, _ = h5io.read_features(tmp_path / "tracks" / "features.h5", n)
        m, _ = h5io.read_match_indices(tmp_path / "tracks" / "matches.h5", *PAIR)
        used = kp[m[:, 0 if n == PAIR[0] else 1]]
        assert len(used) > 50 and _pixel_keep(scene["keep"][n], used).all()


def test_read_mask_rules(tmp_path):
    masks = tmp_path / "masks"
    (masks / "sub").mkdir(parents=True)
    m = np.full((4, 6), 255, np.uint8)
    m[1, 2] = 0
    assert cv2.imwrite(str(masks / "sub" / "a.jpg.png"), m)
    got = read_mask(masks, "sub/a.jpg", (6, 4))
    assert got.dtype == bool and got.shape == (4, 6) and not got[1, 2] and got.sum() == 23
    assert mask_file(masks, "sub/a.jpg") == masks / "sub" / "a.jpg.png"
    assert read_mask(masks, "b.jpg", (6, 4)) is None  # no mask file: nothing masked
    assert read_mask(None, "sub/a.jpg", (6, 4)) is None
    with pytest.raises(SemSfmError, match=r"a\.jpg\.png is 6x4 but image sub/a\.jpg is 8x4"):
        read_mask(masks, "sub/a.jpg", (8, 4))
    (masks / "bad.jpg.png").write_bytes(b"not a png")
    with pytest.raises(SemSfmError, match=r"bad\.jpg\.png .*cannot be read"):
        read_mask(masks, "bad.jpg", (6, 4))
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[0, 0] = (0, 0, 9)  # any non-zero channel keeps the pixel
    assert cv2.imwrite(str(masks / "c.png.png"), rgb)
    assert read_mask(masks, "c.png", (6, 4)).sum() == 1
    with pytest.raises(SemSfmError, match="mask folder .*missing.* does not exist"):
        MaskSet(tmp_path / "missing", tmp_path)
    # pixel-centre points: pixel (2, 1) spans [1.5, 2.5) x [0.5, 1.5); outside the image = masked
    pts = np.array([[2.0, 1.0], [1.51, 0.51], [2.49, 1.49], [2.5, 1.0], [-0.6, 0.0], [5.4, 3.4], [5.6, 3.0]])
    assert points_in_mask(got, pts).tolist() == [False, False, False, True, False, True, False]
    # identity: names + content; a changed mask changes it
    ident = mask_identity(masks, ["sub/a.jpg", "b.jpg", "c.png"])
    assert ident["num_masks"] == 2
    m[0, 0] = 0
    assert cv2.imwrite(str(masks / "sub" / "a.jpg.png"), m)
    assert mask_identity(masks, ["sub/a.jpg", "b.jpg", "c.png"]) != ident


def test_bad_mask_stops_matching_naming_the_file(scene, tmp_path, capsys):
    from sem_sfm.cli import main

    bad = tmp_path / "masks"
    bad.mkdir()
    assert cv2.imwrite(str(bad / f"{PAIR[1]}.png"), np.zeros((10, 10), np.uint8))
    out = tmp_path / "m.h5"
    rc = main(["match", "--image_path", str(scene["images"]), "--pairs_path", str(scene["pairs"]),
               "--output_path", str(out), "--mask_path", str(bad), "--resize_max", "320", "--device", "cpu"])
    err = capsys.readouterr().err
    assert rc != 0 and f"{PAIR[1]}.png is 10x10 but image {PAIR[1]} is 640x480" in err
    assert not out.exists()  # checked before any matching


# ----------------------------------------------------------------------------- retrieval


def test_gem_ignores_masked_cells():
    from sem_sfm.retrieval import cell_weights, gem

    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.random((1, 5, 4, 6)).astype(np.float32))
    wgt = np.ones((4, 6), np.float32)
    wgt[:, 3:] = 0
    pooled = gem(x, 3.0, weight=torch.from_numpy(wgt))
    np.testing.assert_allclose(pooled.numpy(), gem(x[..., :3], 3.0).numpy(), rtol=1e-5)
    y = x.clone()
    y[..., 3:] = 100.0  # what lies under the mask does not matter
    np.testing.assert_allclose(gem(y, 3.0, weight=torch.from_numpy(wgt)).numpy(), pooled.numpy(), rtol=1e-5)
    np.testing.assert_allclose(gem(x, 3.0, weight=torch.ones(4, 6)).numpy(), gem(x, 3.0).numpy(), rtol=1e-5)
    # the weight of a cell is its unmasked fraction
    mask = np.ones((64, 96), bool)
    mask[:, :24] = False  # the left quarter: cell column 0 of 4 once fed at 128x64
    cw = cell_weights(mask, (128, 64), (2, 4))
    np.testing.assert_allclose(cw, [[0, 1, 1, 1], [0, 1, 1, 1]], atol=1e-6)


def test_retrieval_descriptors_pool_only_unmasked_pixels(scene, tmp_path):
    from sem_sfm.retrieval import RetrievalConfig, compute_descriptors

    conf = RetrievalConfig(device="cpu", num_threads=1, resize_max=160)
    names = list(PAIR)
    plain = compute_descriptors(scene["images"], names, conf, progress=False)
    ones = tmp_path / "ones"
    ones.mkdir()
    for n in names:
        assert cv2.imwrite(str(ones / f"{n}.png"), np.full((480, 640), 255, np.uint8))
    np.testing.assert_allclose(compute_descriptors(scene["images"], names, conf, progress=False, mask_path=ones),
                               plain, atol=1e-5)  # an all-keep mask pools as no mask
    half = tmp_path / "half"
    half.mkdir()
    m = np.full((480, 640), 255, np.uint8)
    m[:, 320:] = 0
    assert cv2.imwrite(str(half / f"{names[0]}.png"), m)
    cache = tmp_path / "desc.h5"
    d = compute_descriptors(scene["images"], names, conf, cache, progress=False, mask_path=half)
    assert np.abs(d[0] - plain[0]).max() > 1e-3  # the masked image's descriptor changed
    np.testing.assert_allclose(d[1], plain[1], atol=1e-5)  # the other did not
    # the cache knows the masks: without them the descriptors are recomputed, not served masked
    again = compute_descriptors(scene["images"], names, conf, cache, progress=False)
    np.testing.assert_allclose(again, plain, atol=1e-5)


def test_pairs_cli_retrieval_takes_masks(scene, tmp_path):
    from sem_sfm.cli import main

    out = tmp_path / "pairs.txt"
    assert main(["pairs", "--image_path", str(scene["images"]), "--output_path", str(out), "--mode", "retrieval",
                 "--overlap", "1", "--mask_path", str(scene["masks"])]) == 0
    assert out.read_text().split() == list(PAIR)
    rec = json.loads((tmp_path / "pairs.txt.config.json").read_text())
    assert rec["masks"] == mask_identity(scene["masks"], PAIR)


# ----------------------------------------------------------------------------- SIFT and reconstruct


def test_sift_gets_the_masks(scene, tmp_path):
    """COLMAP's reader is given the same masks: no SIFT keypoint on the object."""
    import pycolmap

    from sem_sfm.errors import NothingReconstructed
    from sem_sfm.mapping import MapConfig, VerifyConfig
    from sem_sfm.sift import SiftConfig, run_sift

    conf = SiftConfig(max_image_size=640, max_num_features=2048, num_threads=1, device="cpu",
                      verify=VerifyConfig(num_threads=1), map=MapConfig(num_threads=1))
    counts = {}
    for label, masks in (("plain", None), ("masked", scene["masks"])):
        out = tmp_path / label
        try:
            run_sift(scene["images"], out, scene["pairs"], conf, mask_path=masks)
        except NothingReconstructed:
            pass  # two views may not map; the keypoints are what is checked
        db = pycolmap.Database.open(str(out / "database.db"))
        try:
            for im in db.read_all_images():
                kp = np.asarray(db.read_keypoints(im.image_id))[:, :2] - 0.5  # COLMAP's corner origin -> centre
                counts[label, im.name] = int((~_pixel_keep(scene["keep"][im.name], kp)).sum()), len(kp)
        finally:
            db.close()
    for n in PAIR:
        assert counts["plain", n][0] >= 20  # SIFT finds keypoints on the object without masks
        assert counts["masked", n][0] == 0 and counts["masked", n][1] >= 200  # none with them, plenty elsewhere


def test_reconstruct_cli_with_masks(tmp_path_factory, tmp_path, capsys):
    """``sem-sfm reconstruct --mask_path`` (given dense matches, so that SEM is not run): the tracks hold no
    keypoint on a masked pixel, the model maps, and changed masks recompute the match stage."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from workflow_scene import get_scene, gt_raw_matches

    from sem_sfm.cli import main
    from sem_sfm.pairs import pairs_exhaustive

    sc = get_scene(tmp_path_factory)
    raw = gt_raw_matches(sc, pairs_exhaustive(sc["names"]), tmp_path / "raw.h5")
    masks = tmp_path / "masks"
    masks.mkdir()
    keep = {}
    for n in sc["names"][:3]:  # a band across the middle of three views
        m = np.full(sc["gt"][n]["depth"].shape, 255, np.uint8)
        m[m.shape[0] // 3: 2 * m.shape[0] // 3] = 0
        assert cv2.imwrite(str(masks / f"{n}.png"), m)
        keep[n] = m > 0
    out = tmp_path / "out"
    argv = ["reconstruct", str(sc["images"]), str(out), "--raw_matches", str(raw), "--mask_path", str(masks)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "masked: matches_raw_masked.h5" in printed and "1 camera (AUTO: one size, no EXIF camera: shared)" in printed
    feats, matches = out / "tracks" / "features.h5", out / "tracks" / "matches.h5"
    checked = 0
    for a, b in h5io.list_matches_pairs(matches):
        m, _ = h5io.read_match_indices(matches, a, b)
        for n, col in ((a, 0), (b, 1)):
            if n in keep and len(m):
                kp, _ = h5io.read_features(feats, n)
                assert _pixel_keep(keep[n], kp[m[:, col]]).all()
                checked += len(m)
    assert checked > 1000
    summary = json.loads((out / "reconstruct.json").read_text())
    assert summary["metrics"]["SEM"]["num_registered"] == len(sc["names"])
    # the same masks: the match stage is cached; one mask less: recomputed
    assert main(argv) == 0
    assert "(cached) given:" in capsys.readouterr().out
    (masks / f"{sc['names'][0]}.png").unlink()
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "given:" in printed and "(cached) given:" not in printed
