"""The comparison report: its numbers are the evaluator's, its page is self-contained."""

from __future__ import annotations

import base64
import json
import math
import re
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from sem_sfm.cli import main
from sem_sfm.evaluate import evaluate_model
from sem_sfm.report import ReportConfig, Side, align_centres, camera_centres, write_report
from synthetic_scene import synthetic_scene_with_images

FAST = ReportConfig(dpi=40)  # small figures: the same content, less drawing time

THETA = 3.0  # degrees: the known rotation of one SEM camera about its own centre
SIM_SCALE = 2.5  # the SIFT model lives in another frame: X' = s R X + t


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A synthetic ground truth with images and a database, and two perturbed models of it.

    SEM: image ``k`` rotated by THETA about its centre (its 5 pairs err by THETA, 10 are exact).
    SIFT: the ground truth in another similarity frame (exact poses) with image ``j`` unregistered.
    """
    root = tmp_path_factory.mktemp("report_scene")
    gt, images, names = synthetic_scene_with_images(root, num_frames=6, num_points3D=150)
    db_path = root / "database.db"

    sem = pycolmap.Reconstruction(str(root / "gt"))
    k_name = names[2]
    im = sem.find_image_with_name(k_name)
    Rd = Rotation.from_rotvec(np.radians(THETA) * np.array([0.2, 1.0, -0.4]) / np.linalg.norm([0.2, 1.0, -0.4]))
    fr = sem.frame(im.frame_id)
    fr.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(Rd.as_matrix()), np.zeros(3)) * fr.rig_from_world
    sem_dir = root / "sem_model"
    sem_dir.mkdir()
    sem.write_binary(str(sem_dir))

    sift = pycolmap.Reconstruction(str(root / "gt"))
    Rs = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    sift.transform(pycolmap.Sim3d(SIM_SCALE, pycolmap.Rotation3d(Rs), np.array([1.0, -4.0, 2.0])))
    j_name = names[4]
    sift.deregister_frame(sift.find_image_with_name(j_name).frame_id)
    sift_dir = root / "sift_model"
    sift_dir.mkdir()
    sift.write_binary(str(sift_dir))
    return dict(root=root, images=images, gt=root / "gt", db=db_path, names=names, k=k_name, j=j_name,
                sem=sem_dir, sift=sift_dir)


def _evaluator(model_dir: Path, gt: Path, tmp: Path) -> dict:
    m = evaluate_model(model_dir, gt, output_path=tmp / f"{model_dir.name}_eval.json")
    m.pop("metrics_path")
    return json.loads(json.dumps(m, default=str))


def _img_sources(page: str) -> list[str]:
    return re.findall(r"""<img[^>]*\ssrc=['"]([^'"]+)['"]""", page)


def test_report_metrics_equal_the_evaluators_and_page_is_self_contained(scene, tmp_path):
    out = tmp_path / "report"
    sides = [Side("SEM", scene["sem"], scene["db"], {"match": 2.0, "map": 1.0}),
             Side("SIFT", scene["sift"], scene["db"], {"extraction": 0.5, "total": 1.5})]
    res = write_report(out, sides, scene["images"], scene["gt"], FAST)

    # Metrics: exactly those of `evaluate_model` run separately on each model.
    on_disk = json.loads((out / "metrics.json").read_text())
    for label in ("SEM", "SIFT"):
        model_dir = scene["sem"] if label == "SEM" else scene["sift"]
        ev = _evaluator(model_dir, scene["gt"], tmp_path)
        got = json.loads(json.dumps(res["metrics"][label], default=str))
        assert got == ev
        ev_disk = json.loads((tmp_path / f"{model_dir.name}_eval.json").read_text())
        ev_disk.pop("metrics_path", None)
        assert on_disk["metrics"][label] == ev_disk
    # ... and they carry the known errors: SEM 10 exact pairs + 5 at THETA; SIFT 10 exact + 5 infinite.
    sem_err = {(a, b): e for a, b, e in res["metrics"]["SEM"]["pair_errors"]}
    assert len(sem_err) == 15
    for (a, b), e in sem_err.items():
        assert e == pytest.approx(THETA if scene["k"] in (a, b) else 0.0, abs=1e-6)
    r0 = 10 / 15
    assert res["metrics"]["SEM"]["auc"]["1"] == pytest.approx(100 * r0)
    # recall is 10/15 from 0, rises linearly to 11/15 at THETA (the next sorted error), then holds at 1
    assert res["metrics"]["SEM"]["auc"]["5"] == pytest.approx(100 * (THETA * (10 + 11) / 30 + (5 - THETA)) / 5)
    assert all(a == pytest.approx(100 * r0) for a in res["metrics"]["SIFT"]["auc"].values())
    assert res["metrics"]["SIFT"]["num_registered"] == 5 and res["failed"] == {}
    # per image: the rotated camera's median pair error is THETA, the others' 0; j unregistered
    med = res["per_image_median_pose_error"]["SEM"]
    assert med[scene["k"]] == pytest.approx(THETA, abs=1e-6)
    assert all(med[n] == pytest.approx(0.0, abs=1e-6) for n in scene["names"] if n != scene["k"])
    assert res["per_image"]["SIFT"][scene["j"]]["registered"] is False
    assert math.isinf(res["per_image_median_pose_error"]["SIFT"][scene["j"]])
    assert res["per_image"]["SEM"][scene["names"][0]]["mean_reprojection_error"] < 1e-6
    # alignment into the ground truth's frame undoes the similarity of the SIFT model
    al = res["alignment"]["SIFT"]
    assert al["num_common"] == 5 and al["rmse_relative"] < 1e-6
    assert al["scale"] == pytest.approx(1 / SIM_SCALE, rel=1e-6)
    # match counts from the database: every pair of the synthetic exhaustive database
    assert len(res["pair_matches"]["SEM"]) == 15
    assert all(r > 0 and v > 0 for _, _, r, v in res["pair_matches"]["SEM"])
    # the worst example pair by SEM's pose error contains the rotated camera, the best does not
    kinds = {ex["kind"]: ex for ex in res["example_pairs"]}
    assert scene["k"] in kinds["worst"]["pair"] and scene["k"] not in kinds["best"]["pair"]

    # The page: every figure embedded as a PNG data URI equal to the file written; nothing external.
    page = (out / "report.html").read_text()
    srcs = _img_sources(page)
    assert len(srcs) == len(res["figures"]) >= 7
    for src, rel in zip(srcs, res["figures"].values()):
        assert src.startswith("data:image/png;base64,")
        data = base64.b64decode(src.split(",", 1)[1])
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert data == (out / rel).read_bytes()
    # plotly.js (the 3D view's library) is inline once; its own text names map-tile and licence
    # addresses it never loads for a 3D scatter, so the check of addresses skips it (tests/test_report_3d.py)
    from plotly.offline import get_plotlyjs

    assert page.count(get_plotlyjs()) == 1
    page = page.replace(get_plotlyjs(), "")
    refs = re.findall(r"""(?:src|href)\s*=\s*['"]([^'"]*)['"]""", page)
    assert all(r.startswith("data:") for r in refs)
    assert not re.search(r"https?://|file:|@import|url\(", page)
    # the table shows the evaluator's formatted numbers
    assert f"{100 * r0:.1f}" in page and "5/6" in page and "6/6" in page


def test_failed_side_is_reported_not_fatal(scene, tmp_path):
    out = tmp_path / "report"
    sides = [Side("SEM", None, None, {"match": 1.0}, error="NothingReconstructed: no model could be built"),
             Side("SIFT", scene["sift"], scene["db"], {})]
    res = write_report(out, sides, scene["images"], scene["gt"], FAST)
    assert res["failed"] == {"SEM": "NothingReconstructed: no model could be built"}
    assert "SEM" not in res["metrics"] and "SIFT" in res["metrics"]
    page = (out / "report.html").read_text()
    assert "SEM built no reconstruction" in page and "FAILED: NothingReconstructed" in page
    assert len(_img_sources(page)) == len(res["figures"])
    # without ground truth: no CDF, the SEM-less report still has every other figure
    res2 = write_report(tmp_path / "nogt", sides, scene["images"], None, FAST)
    assert "pose_cdf" not in res2["figures"] and "models" in res2["figures"]
    assert "auc" not in res2["metrics"]["SIFT"]


def test_cli_compare_reuses_given_models_and_refuses_foreign_report(scene, tmp_path, capsys):
    out = tmp_path / "cmp"
    args = ["compare", str(scene["images"]), str(out), "--reference_model", str(scene["gt"]),
            "--sem_model", str(scene["sem"]), "--sift_model", str(scene["sift"]), "--report_preset", "draft"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "AUC@1 (%)" in printed and "report:" in printed
    m = json.loads((out / "metrics.json").read_text())
    assert m["made_by"] == "sem-sfm compare"
    assert m["metrics"]["SEM"]["auc"]["1"] == pytest.approx(100 * 10 / 15)
    assert (out / "report.html").is_file() and (out / "figures" / "models.png").is_file()
    assert main(args) == 0  # its own report is replaced without --overwrite
    # someone else's report.html is not overwritten
    other = tmp_path / "other"
    other.mkdir()
    (other / "report.html").write_text("<html>mine</html>")
    assert main(["compare", str(scene["images"]), str(other), "--sem_model", str(scene["sem"]),
                 "--sift_model", str(scene["sift"])]) == 2
    assert "report.html exists" in capsys.readouterr().err
    assert (other / "report.html").read_text() == "<html>mine</html>"
    # bad input: a missing image folder is named
    assert main(["compare", str(tmp_path / "nope"), str(out)]) == 2
    assert "nope" in capsys.readouterr().err


def test_align_centres_recovers_a_similarity_despite_an_outlier():
    rng = np.random.default_rng(4)
    C = rng.normal(size=(8, 3))
    R = Rotation.from_euler("zyx", [40, 10, -60], degrees=True).as_matrix()
    T = 0.3 * C @ R.T + np.array([2.0, 0.0, -1.0])
    T[3] += 5.0  # one camera far off
    src = {f"{i}": (c, np.zeros(3)) for i, c in enumerate(C)}
    tgt = {f"{i}": (t, np.zeros(3)) for i, t in enumerate(T)}
    sim, info = align_centres(src, tgt, 0.05)
    assert info["num_inliers"] == 7 and info["scale"] == pytest.approx(0.3, rel=1e-6)
    assert np.allclose(np.asarray(sim.rotation.matrix()), R, atol=1e-6)
    assert align_centres(dict(list(src.items())[:2]), tgt)[0] is None  # too few shared cameras


def test_camera_centres_are_minus_rt_t(scene):
    rec = pycolmap.Reconstruction(str(scene["gt"]))
    for name, (c, d) in camera_centres(rec).items():
        T = rec.find_image_with_name(name).cam_from_world()
        R, t = np.asarray(T.rotation.matrix()), np.asarray(T.translation)
        assert np.allclose(c, -R.T @ t) and np.allclose(d, R[2])


def test_view_frame_up_is_the_ring_normal_even_with_sideways_images():
    """Cameras on a ring above the object, looking down at it, images rolled 90 degrees."""
    from sem_sfm.report import _view_frame

    a = np.radians(np.arange(0, 360, 30))
    C = np.stack([3 * np.cos(a), 3 * np.sin(a), np.full_like(a, 1.5)], 1)
    D = -C / np.linalg.norm(C, axis=1, keepdims=True)  # towards the origin, hence downwards
    U = np.cross(D, [0.0, 0.0, 1.0])  # image "up" horizontal: every view rolled sideways
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    h1, h2, up = _view_frame([C], [D], [U])
    assert np.allclose(up, [0, 0, 1], atol=1e-9)
    assert abs(h1 @ up) < 1e-9 and abs(h2 @ up) < 1e-9 and abs(h1 @ h2) < 1e-9


@pytest.mark.slow
def test_compare_runs_sem_and_sift_on_the_same_pairs_then_reuses_them(tmp_path):
    """End to end on 5 images of the demo scene: both sides run once, the second call reuses them."""
    import shutil

    from sem_sfm.reconstruct import PRESETS as RECON_PRESETS
    from sem_sfm.report import compare

    demo = Path(__file__).resolve().parents[1] / "sample_scenes" / "demo"
    if not (demo / "images").is_dir():
        pytest.skip("sample_scenes/demo is absent")
    img = tmp_path / "images"
    img.mkdir()
    for n in sorted(p.name for p in (demo / "images").iterdir())[:5]:
        shutil.copy(demo / "images" / n, img / n)
    gt = pycolmap.Reconstruction(str(demo / "gt" / "colmap_text"))
    for im in list(gt.images.values()):
        if im.name not in {p.name for p in img.iterdir()}:
            gt.deregister_frame(im.frame_id)
    (tmp_path / "gt").mkdir()
    gt.write_text(str(tmp_path / "gt"))
    conf = RECON_PRESETS.get_conf("default", {"match": {"resize_max": 160, "device": "cpu"}})
    out = tmp_path / "out"
    res = compare(img, out, tmp_path / "gt", conf, FAST)
    assert (out / "report.html").is_file() and res["labels"] == ["SEM", "SIFT"]
    assert (out / "sift" / "pairs.txt").read_text() == (out / "pairs.txt").read_text()  # the same pairs
    for label, sub in (("SEM", "sem"), ("SIFT", "sift")):
        if label in res["failed"]:
            assert label not in res["metrics"]
            continue
        assert json.loads(json.dumps(res["metrics"][label], default=str)) == _evaluator(out / sub, tmp_path / "gt",
                                                                                        tmp_path)
    assert "SIFT" in res["metrics"], res["failed"]
    mtime = (out / "matches_raw.h5").stat().st_mtime
    res2 = compare(img, out, tmp_path / "gt", conf, FAST)
    assert (out / "matches_raw.h5").stat().st_mtime == mtime  # SEM's matches reused, not recomputed
    assert res2["metrics"].keys() == res["metrics"].keys()
