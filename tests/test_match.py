"""sem_sfm.match: coordinates back in original pixels, resumable cache, never a stale cache.

These tests run SEM's small ``cpu`` preset on tiny images. With random weights (when no trained
checkpoint is shipped) the matches carry no meaning, but everything checked here does not
depend on the weights: where image 0's points lie (coarse-cell centres mapped back to the
original image), what is cached, reused and recomputed.
"""

from __future__ import annotations

import json
import warnings

import cv2
import h5py
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sem_sfm import h5io  # noqa: E402
from sem_sfm.errors import SemSfmError  # noqa: E402
from sem_sfm.images import resized_size  # noqa: E402
from sem_sfm.match import MatchConfig, run_match, to_original  # noqa: E402
from sem_sfm.pairs import write_pairs  # noqa: E402

W, H = 256, 192


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """Four views of a random texture shifted by a few pixels."""
    root = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((H + 40, W + 40)) * 255).astype(np.uint8), (0, 0), 2.0)
    names = []
    for k in range(4):
        img = tex[4 * k : 4 * k + H, 6 * k : 6 * k + W]
        name = f"v{k}.png"
        cv2.imwrite(str(root / name), img)
        names.append(name)
    return root, names


def _conf(**kw):
    base = dict(resize_max=128, device="cpu", num_threads=1, preset="cpu")
    base.update(kw)
    return MatchConfig(**base)


def _run(images, tmp, pairs, **kw):
    root, _ = images
    pp = tmp / "pairs.txt"
    write_pairs(pp, pairs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # random weights warning
        return run_match(root, pp, tmp / "matches_raw.h5", _conf(**kw), progress=False)


def test_resize_and_mapping_roundtrip():
    assert resized_size(640, 480, 320) == (320, 240)
    assert resized_size(100, 50, 320) == (100, 50)  # never upsampled
    assert resized_size(640, 480, 0) == (640, 480)
    # pixel centres: the centre of resized pixel 0 covers original pixels 0..1 -> 0.5
    pts = np.array([[0.0, 0.0], [319.0, 239.0]], np.float32)
    np.testing.assert_allclose(to_original(pts, (320, 240), (640, 480)), [[0.5, 0.5], [638.5, 478.5]])


def test_match_writes_original_pixel_coordinates(images, tmp_path):
    root, names = images
    out = _run(images, tmp_path, [(names[0], names[1]), (names[0], names[2])])
    pairs = h5io.list_raw_pairs(out)
    assert sorted(pairs) == [(names[0], names[1]), (names[0], names[2])]
    scale = W / 128  # 256x192 matched at 128x96
    for n0, n1 in pairs:
        k0, k1, s = h5io.read_raw_matches(out, n0, n1)
        assert k0.dtype == np.float32 and k0.shape == k1.shape and s.shape == (len(k0),)
        if len(k0) == 0:
            continue
        # image 0's points are coarse-cell centres 8*i of the resized image, mapped back
        grid = (k0 + 0.5) / scale - 0.5
        np.testing.assert_allclose(grid / 8.0, np.round(grid / 8.0), atol=1e-4)
        assert (k0 >= -0.5).all() and (k0[:, 0] < W).all() and (k0[:, 1] < H).all()
        assert np.isfinite(k1).all() and (s >= 0).all() and (s <= 1).all()
    cfg = h5io.read_attrs(out)["config"]
    assert cfg["match"]["resize_max"] == 128 and "model" in cfg


def test_resume_reuses_done_pairs_and_results_are_deterministic(images, tmp_path):
    root, names = images
    first = [(names[0], names[1]), (names[1], names[2])]
    out = _run(images, tmp_path, first)
    before = {p: h5io.read_raw_matches(out, *p) for p in first}
    # an interrupted run = a file holding only some pairs: a re-run computes only the missing ones
    all_pairs = first + [(names[2], names[3]), (names[0], names[3])]
    _run(images, tmp_path, all_pairs)
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["pairs_reused"] == 2 and info["pairs_matched_this_run"] == 2
    for p in first:
        for a, b in zip(before[p], h5io.read_raw_matches(out, *p)):
            np.testing.assert_array_equal(a, b)
    # recompute one reused pair from scratch in a fresh file: identical (deterministic inference)
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    out2 = _run(images, fresh, [first[1]])
    for a, b in zip(h5io.read_raw_matches(out2, *first[1]), before[first[1]]):
        np.testing.assert_array_equal(a, b)
    # nothing left to do: the file is untouched
    mtime = out.stat().st_mtime_ns
    _run(images, tmp_path, all_pairs)
    assert out.stat().st_mtime_ns == mtime


def test_changed_config_is_never_served_stale(images, tmp_path):
    root, names = images
    pairs = [(names[0], names[1]), (names[2], names[3])]
    out = _run(images, tmp_path, pairs)
    k_old = h5io.read_raw_matches(out, *pairs[0])[0]
    _run(images, tmp_path, pairs, resize_max=96)
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["pairs_reused"] == 0 and info["pairs_matched_this_run"] == 2
    assert h5io.read_attrs(out)["config"]["match"]["resize_max"] == 96
    k_new = h5io.read_raw_matches(out, *pairs[0])[0]
    if len(k_old) and len(k_new):
        # the coarse grid is now 8 px of a 96-px-wide image: a different set of positions
        assert not (len(k_old) == len(k_new) and np.allclose(k_old, k_new))
    # device / batch size do not change results: the cache is reused
    mtime = out.stat().st_mtime_ns
    _run(images, tmp_path, pairs, resize_max=96, batch_size=2)
    assert out.stat().st_mtime_ns == mtime
    assert h5io.read_attrs(out)["config"]["match"]["resize_max"] == 96


def test_batched_equals_unbatched(images, tmp_path):
    root, names = images
    pairs = [(names[0], names[1]), (names[1], names[2]), (names[2], names[3])]
    a = tmp_path / "a"
    b = tmp_path / "b"
    a.mkdir()
    b.mkdir()
    oa = _run(images, a, pairs, batch_size=1)
    ob = _run(images, b, pairs, batch_size=3)
    for p in pairs:
        ka, kb = h5io.read_raw_matches(oa, *p), h5io.read_raw_matches(ob, *p)
        assert len(ka[0]) == len(kb[0])
        for x, y in zip(ka, kb):
            np.testing.assert_allclose(x, y, atol=1e-3)


def test_foreign_output_is_not_overwritten(images, tmp_path):
    root, names = images
    out = tmp_path / "matches_raw.h5"
    with h5py.File(out, "w") as f:
        f["something"] = np.arange(3)
    before = out.read_bytes()
    with pytest.raises(SemSfmError, match="not written by `sem-sfm match`"):
        _run(images, tmp_path, [(names[0], names[1])])
    assert out.read_bytes() == before


def test_match_works_from_a_given_scan_and_scans_alone_otherwise(images, tmp_path, monkeypatch):
    """Handed a scan (as `reconstruct` does), run_match takes the image names from it and never walks the
    folder; on its own it walks it once; a scan of another folder is refused."""
    import shutil

    from sem_sfm import images as images_mod
    from sem_sfm.images import ImageScan, scan_images

    root, names = images
    walks = []
    real_walk = images_mod._candidates
    monkeypatch.setattr(images_mod, "_candidates", lambda *a, **k: walks.append(a[0]) or real_walk(*a, **k))
    pp = tmp_path / "pairs.txt"
    write_pairs(pp, [(names[0], names[1])])
    out = tmp_path / "matches_raw.h5"
    scan = scan_images(root)
    assert len(walks) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run_match(root, pp, out, _conf(), progress=False, scan=scan)
        assert len(walks) == 1  # no second walk
        assert h5io.list_raw_pairs(out) == [(names[0], names[1])]
        # the names are the scan's: a scan without names[1] makes the pair unknown
        partial = ImageScan(names=[names[0], names[2]], sizes={n: scan.sizes[n] for n in (names[0], names[2])},
                            root=str(root))
        with pytest.raises(SemSfmError, match=f"image '{names[1]}' is not among the 2 images"):
            run_match(root, pp, out, _conf(), progress=False, scan=partial)
        other = tmp_path / "other"
        other.mkdir()
        for n in names[:2]:
            shutil.copy(root / n, other / n)
        with pytest.raises(SemSfmError, match="image scan of .*other was handed to a stage of"):
            run_match(root, pp, out, _conf(), progress=False, scan=scan_images(other))
        assert len(walks) == 2
        run_match(root, pp, out, _conf(), progress=False)  # on its own (cached result): one walk of its own
    assert len(walks) == 3


def test_missing_checkpoint_is_an_error(images, tmp_path):
    root, names = images
    with pytest.raises(SemSfmError, match="does not exist"):
        _run(images, tmp_path, [(names[0], names[1])], checkpoint=str(tmp_path / "nope.pt"))


def _texture(kind: int, rng: np.random.Generator) -> np.ndarray:
    hh, ww = 300, 400
    if kind == 0:  # fine noise
        return cv2.GaussianBlur((rng.random((hh, ww)) * 255).astype(np.uint8), (0, 0), 1.0)
    if kind == 1:  # checker-like stripes
        yy, xx = np.mgrid[:hh, :ww]
        return ((np.sin(xx / 6.0) * np.sin(yy / 9.0) > 0) * 200 + 30).astype(np.uint8)
    t = np.full((hh, ww), 128, np.uint8)  # blobs
    for _ in range(60):
        c = (int(rng.integers(0, ww)), int(rng.integers(0, hh)))
        cv2.circle(t, c, int(rng.integers(5, 30)), int(rng.integers(0, 255)), -1)
    return t


@pytest.mark.parametrize("aggregation, share", [("gem", 0.75), ("vlad", 0.6)])
def test_retrieval_prefers_views_of_the_same_scene(tmp_path, aggregation, share):
    """Three scenes x three views (rotated, scaled, shifted crops): the top-2 neighbours by SEM's
    backbone descriptors should be views of the same scene (chance level: 2 of 8). VLAD (the default) gets 7 of 11
    here, GeM 9 of 9: the stripes turned by +-10 degrees give VLAD residuals of opposite signs (cosines down to
    -0.4 between views of the stripes). On real photographs VLAD is the better (test_pairs_cli's fountain test)."""
    from sem_sfm.pairs import pairs_modes
    from sem_sfm.retrieval import RetrievalConfig, compute_descriptors, pairs_from_descriptors

    rng = np.random.default_rng(0)
    names = []
    for s in range(3):
        tex = _texture(s, rng)
        for v in range(3):
            m = cv2.getRotationMatrix2D((200, 150), rng.uniform(-10, 10), rng.uniform(0.9, 1.1))
            m[:, 2] += rng.uniform(-20, 20, 2)
            img = cv2.warpAffine(tex, m, (400, 300))[30:222, 40:296]
            names.append(f"s{s}_v{v}.png")
            cv2.imwrite(str(tmp_path / names[-1]), img)
    conf = RetrievalConfig(device="cpu", resize_max=160, aggregation=aggregation)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        desc = compute_descriptors(tmp_path, names, conf, cache_path=tmp_path / "desc.h5", progress=False)
        assert desc.shape[0] == 9
        np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
        pairs = pairs_from_descriptors(names, desc, 2)
        same = sum(a[:2] == b[:2] for a, b in pairs)
        assert same >= share * len(pairs), pairs
        # cached descriptors are reused exactly
        again = compute_descriptors(tmp_path, names, conf, cache_path=tmp_path / "desc.h5", progress=False)
        np.testing.assert_array_equal(desc, again)
    # registered as a pairs mode of sem_sfm.pairs (`sem-sfm pairs --mode retrieval --overlap K`)
    assert "retrieval" in pairs_modes()


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_maps_back_to_the_stored_frame(tmp_path, orientation):
    """SEM sees the EXIF-upright image; keypoints are written in the stored frame that COLMAP
    uses. Every upright pixel must map to the stored pixel holding the same value."""
    from PIL import Image

    from sem_sfm.images import decode_gray, upright_to_stored
    from sem_sfm.match import _apply

    rng = np.random.default_rng(orientation)
    raw = cv2.GaussianBlur((rng.random((40, 64, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    im = Image.fromarray(raw)  # colour: OpenCV applies EXIF orientation to colour JPEGs
    ex = im.getexif()
    ex[0x0112] = orientation
    path = tmp_path / "x.jpg"
    im.save(path, exif=ex.tobytes(), quality=95)
    up = decode_gray(path, apply_orientation=True)
    stored = decode_gray(path, apply_orientation=False)
    assert stored.shape == (40, 64)
    assert up.shape == ((64, 40) if orientation >= 5 else (40, 64))
    if orientation > 1:
        assert not np.array_equal(up, stored)  # a real re-orientation
    a = upright_to_stored(stored, up)
    vs, us = np.mgrid[0 : up.shape[0], 0 : up.shape[1]]
    pts = np.stack([us.ravel(), vs.ravel()], 1).astype(np.float32)
    q = np.rint(_apply(a, pts)).astype(int)
    assert (q[:, 0] >= 0).all() and (q[:, 0] < 64).all() and (q[:, 1] >= 0).all() and (q[:, 1] < 40).all()
    np.testing.assert_array_equal(stored[q[:, 1], q[:, 0]], up[vs.ravel(), us.ravel()])


def test_match_writes_stored_frame_for_exif_rotated_image(tmp_path):
    """A pair with an EXIF-rotated (orientation 6) JPEG: keypoints land inside the stored frame."""
    from PIL import Image

    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur((rng.random((96, 160, 3)) * 255).astype(np.uint8), (0, 0), 2.0)
    Image.fromarray(tex).save(tmp_path / "a.jpg", quality=95)
    im = Image.fromarray(np.ascontiguousarray(np.rot90(tex, 1)))  # stored sideways (160 x 96 -> 96 wide)
    ex = im.getexif()
    ex[0x0112] = 6  # displayed rotated 90 degrees clockwise = upright like a.jpg
    im.save(tmp_path / "b.jpg", exif=ex.tobytes(), quality=95)
    pp = tmp_path / "pairs.txt"
    write_pairs(pp, [("b.jpg", "a.jpg")])
    out = run_match(tmp_path, pp, tmp_path / "m.h5", _conf(resize_max=0), progress=False)
    k0, k1, _ = h5io.read_raw_matches(out, "b.jpg", "a.jpg")
    assert len(k0) > 0  # deterministic (seeded) weights give a few matches here
    # SEM's image-0 points are upright coarse-cell centres (8i, 8j); upright (u, v) is stored at
    # (x, y) = (v, 159 - u) for this rotation
    np.testing.assert_allclose(k0[:, 0] % 8, 0, atol=1e-3)
    np.testing.assert_allclose((159 - k0[:, 1]) % 8, 0, atol=1e-3)
    assert (k0[:, 0] < 96).all() and (k0[:, 1] < 160).all() and (k0 >= 0).all()


def test_signal_mask_drops_points_on_constant_patches():
    from sem_sfm.match import signal_mask

    rng = np.random.default_rng(1)
    img = np.zeros((64, 96), np.float32)
    img[:, 48:] = rng.random((64, 48))  # left half constant (clipped black), right half textured
    pts = np.array([[10.0, 10.0], [30.0, 50.0], [70.0, 20.0], [90.0, 60.0]])
    np.testing.assert_array_equal(signal_mask(img, pts, 0.5), [False, False, True, True])
    assert signal_mask(img, pts, 0.0).all()
    # a faint but real texture (std about 1.2 grey levels, like sensor noise on a bare wall) passes 0.5
    faint = (100 + rng.normal(0, 1.2, (64, 96))).round().clip(0, 255).astype(np.uint8)
    assert signal_mask(faint, pts, 0.5).all()
    assert not signal_mask(faint, pts, 5.0).any()
    # uint8 is read as grey levels even when a dark image never exceeds 1 (0/1 values: std 0.5 levels)
    dark = rng.integers(0, 2, (64, 96)).astype(np.uint8)
    assert not signal_mask(dark, pts, 2.0).any()
    assert signal_mask(dark.astype(np.float32), pts, 2.0).all()  # the same 0/1 as floats: black and white


def test_match_drops_matches_on_constant_background(tmp_path):
    """Half of each view is an empty black background: no written match may lie on it."""
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur((rng.random((H + 40, W + 40)) * 255).astype(np.uint8), (0, 0), 2.0)
    root = tmp_path / "images"
    root.mkdir()
    for k in range(2):
        img = tex[4 * k : 4 * k + H, 6 * k : 6 * k + W].copy()
        img[:, : W // 2] = 0
        cv2.imwrite(str(root / f"v{k}.png"), img)
    pairs = [("v0.png", "v1.png")]
    counts = {}
    for std in (0.0, 0.5):
        tmp = tmp_path / f"std{std}"
        tmp.mkdir()
        out = _run((root, None), tmp, pairs, min_cell_std=std, resize_max=0)
        k0, k1, _ = h5io.read_raw_matches(out, "v0.png", "v1.png")
        counts[std] = len(k0)
        if std > 0:  # every kept point has signal around it: none deep inside the black half
            assert (k0[:, 0] >= W // 2 - 8).all() and (k1[:, 0] >= W // 2 - 8).all()
    assert counts[0.5] <= counts[0.0]


def test_shipped_weights_by_name(tmp_path, monkeypatch):
    from sem_sfm import match as m

    shipped = m.WEIGHTS_DIR / "default.pt"
    assert m.checkpoint_path("default") == str(shipped)
    assert m.model_identity(m.MatchConfig(checkpoint="default"))["checkpoint"] == str(shipped)
    # a path is a path: a file of that name in the working directory wins over the shipped one
    monkeypatch.chdir(tmp_path)
    (tmp_path / "default").write_bytes(b"x")
    assert m.checkpoint_path("default") == "default"
    assert m.checkpoint_path("sub/default") == "sub/default"
    with pytest.raises(SemSfmError, match=r"nosuch does not exist \(shipped weights by name: .*default"):
        m.model_identity(m.MatchConfig(checkpoint="nosuch"))
