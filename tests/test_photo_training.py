"""Real-photo training data (issue 15): full-circle roll of rendered pairs, homographic pairs over the whole range
users meet, the Debian photo fetcher, and the ``cpu-photo`` training preset."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch


def _roll_between(T01: np.ndarray) -> float:
    """Degrees by which view 1 is turned about its optical axis relative to view 0: the angle, in image 1, of
    view 0's image "up" direction (its -y axis carried into camera 1) against image 1's "up"."""
    up1 = T01[:3, :3] @ np.array([0.0, -1.0, 0.0])
    return math.degrees(math.atan2(up1[0], -up1[1]))


def test_rendered_pairs_roll_over_the_full_circle_only_when_asked():
    from sem_sfm.scenes.sampler import SamplerConfig, sample_pair

    seeds = range(1_000_000, 1_000_008)
    plain = [sample_pair(s, size=(96, 72)) for s in seeds]
    rolled = [sample_pair(s, size=(96, 72), conf=SamplerConfig(roll_deg=180.0, roll_share=1.0)) for s in seeds]
    r_plain = [abs(_roll_between(p["T_0to1"])) for p in plain]
    r_rolled = [abs(_roll_between(p["T_0to1"])) for p in rolled]
    assert max(r_plain) < 30, r_plain  # the natural roll: N(0, 3) degrees per view, plus the look-at geometry
    assert max(r_rolled) > 90 and sum(r > 45 for r in r_rolled) >= 4, r_rolled
    # roll 0 draws no extra random number: the default config gives the pairs it gave before the option existed
    again = sample_pair(seeds[0], size=(96, 72), conf=SamplerConfig(roll_deg=0.0, roll_share=1.0))
    assert np.array_equal(again["image1"], plain[0]["image1"])
    # the rolled pair's ground truth is exact: a pixel of view 0 and its correspondence in view 1 have the
    # same 3D point (depth-consistent warp both ways)
    from sem_sfm.scenes.gt import correspond

    p = rolled[int(np.argmax(r_rolled))]
    ys, xs = np.nonzero(p["depth0"] > 0)
    pts = np.stack([xs, ys], 1)[:: max(1, len(xs) // 200)].astype(np.float64)
    x1, ok = correspond(pts, p["depth0"], p["depth1"], p["K0"], p["K1"], p["T_0to1"], rel_tol=0.02)
    assert ok.mean() > 0.2
    back, ok2 = correspond(x1[ok], p["depth1"], p["depth0"], p["K1"], p["K0"], np.linalg.inv(p["T_0to1"]), rel_tol=0.02)
    err = np.linalg.norm(back[ok2] - pts[ok][ok2], axis=1)
    assert np.median(err) < 0.6


def _photos(tmp_path, n=2):
    import cv2

    rng = np.random.default_rng(0)
    d = tmp_path / "photos"
    d.mkdir(exist_ok=True)
    for k in range(n):
        img = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2.0)
        img = (img - img.min()) / (img.max() - img.min()) * 200
        for _ in range(60):
            c = tuple(int(v) for v in rng.integers(0, [640, 480]))
            cv2.circle(img, c, int(rng.integers(4, 40)), float(rng.uniform(0, 255)), -1)
        cv2.imwrite(str(d / f"p{k}.png"), img.astype(np.uint8))
    return d


def _angle_scale(H: np.ndarray, w: int, h: int) -> tuple[float, float]:
    """Rotation (degrees) and scale of H's local affine map at the frame's centre."""
    c = np.array([(w - 1) / 2, (h - 1) / 2, 1.0])
    q = H @ c
    J = (H[:2, :2] * q[2] - np.outer(q[:2], H[2, :2])) / q[2] ** 2
    return math.degrees(math.atan2(J[1, 0] - J[0, 1], J[0, 0] + J[1, 1])), math.sqrt(abs(np.linalg.det(J)))


def test_homographic_pairs_cover_any_rotation_and_half_to_double_scale(tmp_path):
    from sem_sfm.training.datasets import HomographicPairs

    d = _photos(tmp_path)
    wide = HomographicPairs(d, length=60, size=(160, 120), seed=3, max_rotation_deg=180, scale_range=(0.5, 2.0),
                            max_perspective=0.0, strong_photometric=True)
    narrow = HomographicPairs(d, length=60, size=(160, 120), seed=3)
    a_w, s_w = zip(*(_angle_scale(wide[i]["H_0to1"].numpy(), 160, 120) for i in range(60)))
    a_n, _ = zip(*(_angle_scale(narrow[i]["H_0to1"].numpy(), 160, 120) for i in range(60)))
    assert max(np.abs(a_n)) < 30
    assert max(a_w) > 120 and min(a_w) < -120  # both ways round, past a quarter turn
    assert min(s_w) < 0.65 and max(s_w) > 1.6 and min(s_w) >= 0.5 - 1e-6 and max(s_w) <= 2.0 + 1e-6
    # deterministic per index, and the strong augmentation changes pixels, not geometry
    s0, s1 = wide[5], wide[5]
    assert torch.equal(s0["image1"], s1["image1"])
    plain = HomographicPairs(d, length=60, size=(160, 120), seed=3, max_rotation_deg=180, scale_range=(0.5, 2.0),
                             max_perspective=0.0)
    assert torch.equal(plain[5]["H_0to1"], s0["H_0to1"])
    assert not torch.equal(plain[5]["image1"], s0["image1"])


def test_homographic_ground_truth_holds_at_full_rotation(tmp_path):
    """Image 1 is image 0 carried by H (same content, before augmentation), whatever the turn: compare the
    two views' gradients through H."""
    import cv2

    from sem_sfm.training.datasets import HomographicPairs

    ds = HomographicPairs(_photos(tmp_path, 1), length=8, size=(160, 120), seed=7, max_rotation_deg=180,
                          scale_range=(0.5, 2.0), max_perspective=0.3)
    corr = []
    for i in range(8):
        s = ds[i]
        H = s["H_0to1"].numpy()
        i0, i1 = s["image0"][0].numpy(), s["image1"][0].numpy()
        w = cv2.warpPerspective(i0, H, (160, 120))
        m = s["mask1"].numpy() & (cv2.warpPerspective(np.ones_like(i0), H, (160, 120)) > 0.99)
        if m.sum() < 500:
            continue
        g = lambda x: cv2.Laplacian(cv2.GaussianBlur(x, (0, 0), 2.0), cv2.CV_32F)[m]  # noqa: E731
        corr.append(np.corrcoef(g(w), g(i1))[0, 1])
    assert len(corr) >= 4 and np.median(corr) > 0.6, corr


def _fake_package(tmp_path: Path, name: str, version: str, files: dict[str, np.ndarray]) -> Path:
    import cv2

    root = tmp_path / f"build_{name}"
    (root / "DEBIAN").mkdir(parents=True)
    (root / "DEBIAN" / "control").write_text(
        f"Package: {name}\nVersion: {version}\nArchitecture: all\nMaintainer: t <t@t>\nDescription: test\n")
    for rel, img in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / rel), img)
    deb = tmp_path / f"{name}_{version}_all.deb"
    subprocess.run(["dpkg-deb", "--build", "--root-owner-group", str(root), str(deb)], check=True, capture_output=True)
    return deb


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs Debian's dpkg-deb")
def test_fetch_photos_unpacks_resizes_and_records_licences(tmp_path, monkeypatch):
    """``fetch_photos`` with a stand-in ``apt-get`` on PATH that hands out a real .deb built here: what it
    writes, the manifest, resuming, and a clear error for a missing file."""
    from sem_sfm.errors import SemSfmError
    from sem_sfm.training.photos import PhotoSource, fetch_photos

    rng = np.random.default_rng(0)
    big = rng.integers(0, 255, (900, 1800, 3), np.uint8)
    deb = _fake_package(tmp_path, "test-wallpapers", "1.0-1", {"usr/share/backgrounds/a.jpg": big,
                                                               "usr/share/backgrounds/b.png": big[:300, :400],
                                                               "usr/share/wallpapers/X/images/a.jpg": big[:200],
                                                               "usr/share/wallpapers/Y/images/a.jpg": big[:100]})
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "apt.log"
    (bin_dir / "apt-get").write_text(f"#!/bin/sh\necho \"$@\" >> {log}\ncp {deb} .\n")
    (bin_dir / "apt-get").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    src = (PhotoSource("test-wallpapers", "1.0-1", "CC0-1.0", (("usr/share/backgrounds/a.jpg", "A"),
                                                                ("usr/share/backgrounds/b.png", "B"),
                                                                ("usr/share/wallpapers/X/images/a.jpg", "X"),
                                                                ("usr/share/wallpapers/Y/images/a.jpg", "Y"))),)
    out = tmp_path / "photos"
    manifest = fetch_photos(out, max_side=600, sources=src)
    m = json.loads(manifest.read_text())
    assert [p["source_file"] for p in m["photos"]][:2] == ["usr/share/backgrounds/a.jpg", "usr/share/backgrounds/b.png"]
    # files of the same name in different folders stay apart: every photo its own file
    assert len({p["file"] for p in m["photos"]}) == 4 and len(list(out.glob("*.jpg"))) == 4
    assert {p["licence"] for p in m["photos"]} == {"CC0-1.0"} and m["photos"][0]["version"] == "1.0-1"
    import cv2

    a = cv2.imread(str(out / m["photos"][0]["file"]))
    assert a.shape[:2] == (300, 600)  # longer side 600, aspect kept
    assert log.read_text().split() == ["download", "test-wallpapers=1.0-1"]
    # resumable: a complete folder is not fetched again
    fetch_photos(out, max_side=600, sources=src)
    assert log.read_text().count("download") == 1
    bad = (PhotoSource("test-wallpapers", "1.0-1", "CC0-1.0", (("usr/share/backgrounds/missing.jpg", "C"),)),)
    with pytest.raises(SemSfmError, match="missing.jpg"):
        fetch_photos(tmp_path / "other", sources=bad)


def test_cpu_photo_preset_trains_on_photos_and_rolled_renders(tmp_path):
    from sem_sfm.training.config import TRAIN_PRESETS
    from sem_sfm.training.datasets import HomographicPairs, MixedPairs, RenderedPairs, collate
    from sem_sfm.training.supervision import supervise
    from sem_sfm.training.trainer import build_dataset

    d = _photos(tmp_path)
    conf = TRAIN_PRESETS.get_conf("cpu-photo", {"homography_path": str(d), "photo_folder": str(d), "cache_dir": "",
                                                "image_size": [128, 96]})
    ds = build_dataset(conf)
    assert isinstance(ds, MixedPairs)
    rendered, homo = ds.datasets
    assert isinstance(rendered, RenderedPairs) and isinstance(homo, HomographicPairs)
    assert rendered.sampler.roll_deg == 30 and rendered.sampler.photo_share > 0
    assert rendered.sampler.hfov_ratio == 0.6 and rendered.sampler.near_share == 0.5 and rendered.overlap == (0.15, 0.8)
    assert homo.max_rotation_deg == 30 and homo.scale_range == (0.5, 2.0) and homo.strong
    for i in range(2):  # one rendered, one homographic item, each with ground truth the loss can use
        gt = supervise(collate([ds[i]]))
        assert len(gt["b_ids"]) > 10
    # validation stays the upright default pairs, whatever the training data
    val = build_dataset(conf, "val")
    assert val.sampler is None and val.split == "val" and val.overlap == (0.3, 0.8)


def _tiny(photos, **kw):
    from sem_sfm.training.config import TRAIN_PRESETS

    base = {"data": "homographic", "homography_path": str(photos), "image_size": [128, 96], "train_pairs": 4,
            "val_every": 0, "warmup_steps": 3, "lr": 1e-3, "cache_dir": "", "ckpt_every": 1000, "log_every": 1,
            "steps": 4}
    base.update(kw)
    return TRAIN_PRESETS.get_conf("cpu", base)


def test_compact_state_resumes_the_run_on_another_machine(tmp_path):
    """A compact state (fp16 weights, bf16 moments) is much smaller than the full one and resumes the run in an
    empty folder at the same step, ending where the uninterrupted run ends up to the rounding."""
    from sem_sfm.training.trainer import Trainer

    torch.set_num_threads(1)
    photos = _photos(tmp_path)
    conf = _tiny(photos)
    a = Trainer(conf, tmp_path / "a")
    a.run(progress=False)
    b = Trainer(conf, tmp_path / "b")
    b.run(steps=2, progress=False)
    at2 = {k: v.clone() for k, v in b.model.state_dict().items()}
    small = b.save_state(tmp_path / "carried" / "compact.pt", compact=True)
    assert small.stat().st_size < 0.55 * (tmp_path / "b" / "last.pt").stat().st_size  # 16 bits, not 32
    fresh = tmp_path / "fresh"  # a bare machine: only what was carried
    fresh.mkdir()
    shutil.copy(tmp_path / "b" / "config.json", fresh / "config.json")
    c = Trainer(conf, fresh, resume_from=small)
    assert c.step == 2
    c.run(progress=False)
    assert c.step == 4
    sa, sc = a.model.state_dict(), c.model.state_dict()

    def dist(x, y):
        return float(sum(((x[k] - y[k]).float() ** 2).sum() for k in x if x[k].is_floating_point()) ** 0.5)

    # the rounding moves the weights by a small part of what the last two steps moved them (measured: 2 %)
    assert dist(sa, sc) < 0.1 * dist(sa, at2), (dist(sa, sc), dist(sa, at2))
    # another run's state is refused
    from sem_sfm.errors import SemSfmError

    with pytest.raises(SemSfmError, match="another training configuration"):
        Trainer(_tiny(photos, lr=5e-4), tmp_path / "other", resume_from=small)


def test_worker_processes_load_the_same_batches(tmp_path):
    from sem_sfm.training.trainer import Trainer

    photos = _photos(tmp_path)
    here = Trainer(_tiny(photos), tmp_path / "a")
    workers = Trainer(_tiny(photos, num_workers=2), tmp_path / "b")
    for x, y in zip(here.batches(1, 4), workers.batches(1, 4)):
        assert x["pair_id"] == y["pair_id"] and torch.equal(x["image1"], y["image1"])


def test_train_gpu_script_runs_chunks_that_resume_on_a_bare_machine(tmp_path):
    """``pipelines/train_gpu.sh`` on the CPU (``DEVICE=cpu``), tiny configuration: a first chunk whose time
    budget stops it after one step, then a second chunk in an empty folder holding only what the first brought
    back, which resumes and finishes the run."""
    from sem_sfm.model import SEM

    repo = Path(__file__).resolve().parents[1]
    photos = _photos(tmp_path)
    sets = []
    for kv in ("data=homographic", f"homography_path={photos}", "image_size=[96,64]", "train_pairs=4",
               "val_every=0", "steps=3", "ckpt_every=1000", "log_every=10", "threads=1", "init_checkpoint=\"\"",
               "model_preset=\"cpu\""):
        sets += ["--set", kv]
    env = {**os.environ, "DEVICE": "cpu"}
    run1, out1 = tmp_path / "run1", tmp_path / "out1"
    r = subprocess.run(["bash", str(repo / "pipelines/train_gpu.sh"), str(run1), str(out1), "0.001", "cpu", *sets],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert {"compact.pt", "metrics.jsonl", "config.json", "last_fp16.pt"} <= {p.name for p in out1.iterdir()}
    steps = [json.loads(line)["step"] for line in (out1 / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1]
    run2, out2 = tmp_path / "run2", tmp_path / "out2"
    run2.mkdir()
    for name in ("compact.pt", "metrics.jsonl", "config.json"):
        shutil.copy(out1 / name, run2 / name)
    r = subprocess.run(["bash", str(repo / "pipelines/train_gpu.sh"), str(run2), str(out2), "5", "cpu", *sets],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    steps = [json.loads(line)["step"] for line in (out2 / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 3]  # log_every 10: the first chunk's line is the budget's flush, the second the end's
    SEM.from_checkpoint(out2 / "last_fp16.pt")


def test_mixed_batches_hold_one_source_each(tmp_path):
    """Batch 4 of mixed data: each batch is all rendered or all homographic (they would not collate), the two
    take turns, and at batch 1 the order is the plain interleaving of earlier runs."""
    from sem_sfm.training.trainer import Trainer

    photos = _photos(tmp_path)
    kw = {"data": "mixed", "overlap": [0.3, 0.8], "image_size": [96, 64], "train_pairs": 8}
    tr = Trainer(_tiny(photos, batch_size=4, **kw), tmp_path / "a")
    kinds = []
    for step in range(4):
        idx = tr.batch_indices(step)
        assert len(set(i % 2 for i in idx)) == 1 and len(set(idx)) == 4
        kinds.append(idx[0] % 2)
    assert kinds == [0, 1, 0, 1]
    b = tr.batch_at(1)
    assert b["H_0to1"].shape == (4, 3, 3) and all(p.startswith("homography:") for p in b["pair_id"])
    one = Trainer(_tiny(photos, batch_size=1, **kw), tmp_path / "b")
    assert [one.batch_indices(s) for s in range(5)] == [[0], [1], [2], [3], [4]]
