"""The report's interactive 3D view: plotly traces that hold each model's points and cameras, in the
ground truth's frame, inside a self-contained page that stays small.

The figure is read back from ``report.html`` itself (the JSON that the page hands to ``Plotly.newPlot``),
so these tests check what a browser would draw, not an intermediate structure.
"""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from sem_sfm.report import VIEW3D_DIV_ID, ReportConfig, Side, camera_corner_rays, write_report

plotly = pytest.importorskip("plotly")  # a declared dependency; the import names it if it is missing
from plotly.offline import get_plotlyjs  # noqa: E402
from synthetic_scene import synthetic_scene_with_images

FAST = ReportConfig(dpi=30, num_example_pairs=0)  # the PNG figures are not under test here
SIM_SCALE = 2.5
DEMO = Path(__file__).resolve().parents[1] / "sample_scenes" / "demo"


def _sim():
    R = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    return pycolmap.Sim3d(SIM_SCALE, pycolmap.Rotation3d(R), np.array([1.0, -4.0, 2.0]))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A synthetic ground truth (8 images, 300 points) and two models of it.

    SEM: the ground truth itself (its frame). SIFT: the ground truth moved by a similarity, one image
    unregistered, so only the alignment can bring it back onto the ground truth.
    """
    root = tmp_path_factory.mktemp("report3d")
    gt, images, names = synthetic_scene_with_images(root, num_frames=8, num_points3D=300)
    db_path = root / "database.db"
    sem_dir, sift_dir = root / "sem", root / "sift"
    sem_dir.mkdir()
    gt.write_binary(str(sem_dir))
    sift = pycolmap.Reconstruction(str(root / "gt"))
    sift.transform(_sim())
    j_name = names[3]
    sift.deregister_frame(sift.find_image_with_name(j_name).frame_id)
    sift_dir.mkdir()
    sift.write_binary(str(sift_dir))
    return dict(root=root, images=images, gt=root / "gt", db=db_path, names=names, j=j_name,
                sem=sem_dir, sift=sift_dir)


# ----------------------------------------------------------------------------- reading the page


def plotly_figure(page: str, div_id: str = VIEW3D_DIV_ID) -> tuple[list[dict], dict]:
    """``(data, layout)`` passed to ``Plotly.newPlot("<div_id>", data, layout, config)`` in ``page``."""
    m = re.search(r'Plotly\.newPlot\(\s*"' + re.escape(div_id) + r'"\s*,\s*', page)
    assert m, "no Plotly.newPlot call for the 3D view in the page"
    dec = json.JSONDecoder()
    data, end = dec.raw_decode(page, m.end())
    rest = re.match(r"\s*,\s*", page[end:])
    layout, _ = dec.raw_decode(page, end + rest.end())
    return data, layout


def _array(v) -> np.ndarray:
    """A trace coordinate: plotly's base64 typed array ``{"dtype", "bdata"}`` or a JSON list (None: gap)."""
    if isinstance(v, dict):
        a = np.frombuffer(base64.b64decode(v["bdata"]), dtype=np.dtype(v["dtype"]))
        return a.reshape(v["shape"]) if "shape" in v and isinstance(v["shape"], list) else a
    return np.array([np.nan if x is None else x for x in v], dtype=np.float64)


def xyz(trace: dict) -> np.ndarray:
    return np.stack([_array(trace[k]) for k in "xyz"], axis=1).astype(np.float64)


def traces_by(data: list[dict]) -> dict[tuple[str, str], dict]:
    out = {(t["meta"]["model"], t["meta"]["kind"]): t for t in data}
    assert len(out) == len(data), "two traces of the same model and kind"
    return out


def frusta(trace: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``name -> (apex (3,), corners (4, 3))`` from a camera trace (12 vertices per camera:
    ``c0 C c1 c0 c3 c2 c1 gap c2 C c3 gap``)."""
    P = xyz(trace)
    assert len(P) % 12 == 0
    blocks = P.reshape(-1, 12, 3)
    names = trace["text"][::12]
    out = {}
    for name, b in zip(names, blocks):
        assert np.allclose(b[1], b[9]) and np.isnan(b[7]).all() and np.isnan(b[11]).all()
        assert np.allclose(b[0], b[3]) and np.allclose(b[2], b[6]) and np.allclose(b[5], b[8])
        out[name] = (b[1], b[[0, 2, 5, 4]])
    assert len(out) == len(names), "a camera drawn twice"
    return out


def _model_points(path) -> np.ndarray:
    rec = pycolmap.Reconstruction(str(path))
    return np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)


def _gt_centres(path) -> dict[str, np.ndarray]:
    rec = pycolmap.Reconstruction(str(path))
    return {im.name: np.asarray(im.projection_center()) for im in rec.images.values() if im.has_pose}


def _rows_match(A: np.ndarray, B: np.ndarray, atol: float) -> bool:
    """Every row of ``A`` is within ``atol`` of some row of ``B``."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(B).query(A)
    return bool(np.all(d <= atol))


# ----------------------------------------------------------------------------- tests


def test_3d_view_draws_every_model_in_the_ground_truths_frame(scene, tmp_path):
    out = tmp_path / "r"
    sides = [Side("SEM", scene["sem"], scene["db"]), Side("SIFT", scene["sift"], scene["db"])]
    res = write_report(out, sides, scene["images"], scene["gt"], FAST)
    page = (out / "report.html").read_text()
    data, layout = plotly_figure(page)
    tr = traces_by(data)
    assert set(tr) == {("SEM", "points"), ("SEM", "cameras"), ("SIFT", "points"), ("SIFT", "cameras"),
                       ("ground truth", "cameras")}
    assert all(t["type"] == "scatter3d" for t in data)
    gt_pts = _model_points(scene["gt"])  # SEM's points; SIFT's are the same, moved by the similarity
    gt_c = _gt_centres(scene["gt"])
    spread = float(np.sqrt(np.mean(np.sum((np.array(list(gt_c.values())) - np.mean(list(gt_c.values()), 0)) ** 2, 1))))

    # points: all of them (300 < cap), and after the alignment SIFT's lie on the ground truth's
    for lab in ("SEM", "SIFT"):
        P = xyz(tr[(lab, "points")])
        assert len(P) == len(gt_pts) == tr[(lab, "points")]["meta"]["num_total"]
        assert _rows_match(P, gt_pts, 1e-5 * spread) and _rows_match(gt_pts, P, 1e-5 * spread)
    assert not _rows_match(_model_points(scene["sift"]), gt_pts, 1e-2 * spread)  # it did need the alignment

    # cameras: one frustum per registered image, its apex on the ground truth's camera centre
    sem_f, sift_f, gt_f = (frusta(tr[(lab, "cameras")]) for lab in ("SEM", "SIFT", "ground truth"))
    assert set(sem_f) == set(gt_f) == set(scene["names"])
    assert set(sift_f) == set(scene["names"]) - {scene["j"]}  # the unregistered image is not drawn
    for f in (sem_f, sift_f, gt_f):
        for name, (apex, corners) in f.items():
            assert np.allclose(apex, gt_c[name], atol=1e-6 * spread)
            # ... and its image corners on the ground truth's: the rotation was aligned too
            assert np.allclose(corners, gt_f[name][1], atol=1e-6 * spread)
    # the corners are the rays through the image corners (depth = frustum_size x spread)
    rays = camera_corner_rays(pycolmap.Reconstruction(str(scene["gt"])))
    name = scene["names"][0]
    apex, corners = gt_f[name]
    depth = FAST.frustum_size * spread
    assert np.allclose(corners - apex, depth * rays[name], atol=1e-9 * spread)
    assert np.allclose(np.linalg.norm(corners - apex, axis=1), depth * np.linalg.norm(rays[name], axis=1))

    info = res["view3d"]
    assert info["models"]["SIFT"] == {"num_points": 300, "num_points_shown": 300, "num_cameras": 7}
    assert info["ground_truth"] == {"num_cameras": 8} and info["not_shown"] == {}
    assert info["point_cap"] == FAST.max_points_3d and info["plotly_version"] == plotly.__version__
    assert layout["scene"]["aspectmode"] == "manual"
    assert "SIFT: 7 cameras, all 300 points" in page


def test_3d_view_caps_points_with_a_fixed_subset(scene, tmp_path):
    conf = ReportConfig(dpi=30, num_example_pairs=0, max_points_3d=40)
    sides = [Side("SEM", scene["sem"]), Side("SIFT", scene["sift"])]
    pts = []
    for run in ("a", "b"):
        write_report(tmp_path / run, sides, scene["images"], scene["gt"], conf)
        data, _ = plotly_figure((tmp_path / run / "report.html").read_text())
        tr = traces_by(data)
        P = {lab: xyz(tr[(lab, "points")]) for lab in ("SEM", "SIFT")}
        assert all(len(p) == 40 for p in P.values())  # min(300 points, cap 40)
        assert tr[("SEM", "points")]["meta"]["num_total"] == 300
        assert "40 of 300 points" in tr[("SEM", "points")]["name"]
        gt_pts = _model_points(scene["gt"])
        assert all(_rows_match(p, gt_pts, 1e-4) for p in P.values())  # a subset of the model's points
        assert len(np.unique(np.round(P["SEM"], 5), axis=0)) == 40  # drawn without repeats
        pts.append(P)
    assert all(np.array_equal(pts[0][k], pts[1][k]) for k in pts[0])  # the same subset every time


def test_3d_view_without_sift_shows_sem_and_says_so(scene, tmp_path):
    sides = [Side("SEM", scene["sem"]), Side("SIFT", None, error="NothingReconstructed: no initial pair")]
    res = write_report(tmp_path / "r", sides, scene["images"], None, FAST)  # no ground truth either
    page = (tmp_path / "r" / "report.html").read_text()
    data, _ = plotly_figure(page)
    assert set(traces_by(data)) == {("SEM", "points"), ("SEM", "cameras")}
    assert len(frusta(traces_by(data)[("SEM", "cameras")])) == 8
    assert res["view3d"]["not_shown"] == {"SIFT": "built no model (NothingReconstructed: no initial pair)"}
    assert "SIFT is not in the 3D view:</b> built no model (NothingReconstructed: no initial pair)" in page
    # a model that cannot be aligned (2 images shared with the ground truth) is left out, and named
    two = pycolmap.Reconstruction(str(scene["sift"]))
    for im in list(two.images.values()):
        if im.has_pose and im.name not in scene["names"][:2]:
            two.deregister_frame(im.frame_id)
    (tmp_path / "two").mkdir()
    two.write_binary(str(tmp_path / "two"))
    res1 = write_report(tmp_path / "r1", [Side("SEM", scene["sem"]), Side("SIFT", tmp_path / "two")],
                        scene["images"], scene["gt"], FAST)
    page1 = (tmp_path / "r1" / "report.html").read_text()
    assert set(traces_by(plotly_figure(page1)[0])) == {("SEM", "points"), ("SEM", "cameras"),
                                                        ("ground truth", "cameras")}
    why = "not aligned to the target frame (fewer than 3 shared registered images)"
    assert res1["view3d"]["not_shown"] == {"SIFT": why} and f"SIFT is not in the 3D view:</b> {why}" in page1
    # neither model: the page is still written and says why there is no 3D view
    res2 = write_report(tmp_path / "none", [Side("SEM", None, error="x"), Side("SIFT", None, error="y")],
                        scene["images"], None, FAST)
    page2 = (tmp_path / "none" / "report.html").read_text()
    assert "Plotly.newPlot" not in page2 and "No 3D view: no model to draw" in page2
    assert res2["view3d"]["error"] == "no model to draw"


def test_3d_view_aligns_to_sift_without_ground_truth(scene, tmp_path):
    """No reference: SEM is brought into SIFT's frame (the target), where SIFT's cameras are."""
    res = write_report(tmp_path / "r", [Side("SEM", scene["sem"]), Side("SIFT", scene["sift"])],
                       scene["images"], None, FAST)
    tr = traces_by(plotly_figure((tmp_path / "r" / "report.html").read_text())[0])
    assert ("ground truth", "cameras") not in tr
    sem_f, sift_f = frusta(tr[("SEM", "cameras")]), frusta(tr[("SIFT", "cameras")])
    for name, (apex, corners) in sift_f.items():
        assert np.allclose(sem_f[name][0], apex, atol=1e-5 * SIM_SCALE)
        assert np.allclose(sem_f[name][1], corners, atol=1e-5 * SIM_SCALE)
    assert res["alignment"]["target"] == "SIFT" and "aligned to SIFT" in res["view3d"]["frame"]


def test_page_with_3d_view_loads_nothing_from_outside(scene, tmp_path):
    write_report(tmp_path / "r", [Side("SEM", scene["sem"]), Side("SIFT", scene["sift"])],
                 scene["images"], scene["gt"], FAST)
    page = (tmp_path / "r" / "report.html").read_text()
    js = get_plotlyjs()
    assert page.count(js) == 1  # plotly.js inline, once, unmodified
    rest = page.replace(js, "")
    assert not re.search(r"<script[^>]*\ssrc\s*=", page, re.I)  # no script file of any origin
    assert not re.search(r"<link\b|<iframe\b|@import", rest, re.I)
    assert not re.search(r"https?://|file:|url\(", rest)  # outside the library: no address at all
    refs = re.findall(r"""(?:src|href)\s*=\s*['"]([^'"]*)['"]""", rest)
    assert all(r.startswith("data:") for r in refs)
    assert len(re.findall(r"Plotly\.newPlot\(", rest)) == 1


@pytest.mark.skipif(not (DEMO / "images").is_dir(), reason="sample_scenes/demo is absent")
@pytest.mark.filterwarnings("ignore:Data has no positive values")  # the points have no tracks: empty log plot
def test_demo_sized_report_stays_under_10_mb(tmp_path):
    """The demo's 16 images and ground truth, with two models of 60,000 points each (3x the cap; SEM
    and SIFT make 2,000-4,000 on the demo) and the example-pair figures of the demo's photographs (the
    largest PNGs of a real report): the page stays under 10 MB and draws the cap."""
    gt_dir = DEMO / "gt" / "colmap_text"
    rng = np.random.default_rng(1)
    paths = {}
    for k, lab in enumerate(("SEM", "SIFT")):
        rec = pycolmap.Reconstruction(str(gt_dir))
        if lab == "SIFT":
            rec.transform(_sim())
        for X in rng.normal(size=(60000, 3)):
            rec.add_point3D(X, pycolmap.Track(), rng.integers(0, 255, 3).astype(np.uint8))
        paths[lab] = tmp_path / lab
        paths[lab].mkdir()
        rec.write_binary(str(paths[lab]))
    names = sorted(p.name for p in (DEMO / "images").iterdir())
    (tmp_path / "pairs.txt").write_text("".join(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1:]))
    out = tmp_path / "r"
    res = write_report(out, [Side(lab, p) for lab, p in paths.items()], DEMO / "images", gt_dir, ReportConfig(),
                       pairs_path=tmp_path / "pairs.txt")
    assert len(res["example_pairs"]) == ReportConfig().num_example_pairs  # the photographs are in the page
    size = (out / "report.html").stat().st_size
    print(f"demo-sized report.html: {size / 1e6:.2f} MB")
    assert size < 10_000_000, f"report.html is {size / 1e6:.2f} MB"
    tr = traces_by(plotly_figure((out / "report.html").read_text())[0])
    cap = ReportConfig().max_points_3d
    for lab in ("SEM", "SIFT"):
        assert len(xyz(tr[(lab, "points")])) == min(60000, cap)
        assert len(frusta(tr[(lab, "cameras")])) == 16
    assert res["view3d"]["models"]["SEM"] == {"num_points": 60000, "num_points_shown": cap, "num_cameras": 16}
