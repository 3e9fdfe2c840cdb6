"""Evaluator: relative pose errors and AUCs against analytically known perturbations."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from sem_sfm.cli import main
from sem_sfm.errors import SemSfmError
from sem_sfm.evaluate import (
    aligned_pose_errors,
    compare_models,
    evaluate_model,
    format_table,
    pose_auc,
    relative_pose_errors,
)

NAMES = ["a.png", "b.png", "c.png", "d.png", "sub/e.png"]


def random_poses(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` cam_from_world poses ``(R, t)``: random orientations, centres spread over ~2 units."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = Rotation.random(random_state=rng).as_matrix()
        c = rng.normal(size=3)
        out.append((R, -R @ c))
    return out


def build(poses, names, ids=None, unregistered=()) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 500.0, 640, 480)
    rec.add_camera_with_trivial_rig(cam)
    for k, (name, (R, t)) in enumerate(zip(names, poses)):
        iid = ids[k] if ids else k + 1
        im = pycolmap.Image(name=name, camera_id=1, image_id=iid)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        if name in unregistered:
            rec.deregister_frame(iid)
    return rec


def similarity(poses, s: float, Rs: np.ndarray, ts: np.ndarray):
    """The same cameras in the world ``X' = s Rs X + ts``: cam_from_world' = (R Rs^T, s t - R Rs^T ts)."""
    return [(R @ Rs.T, s * t - R @ Rs.T @ ts) for R, t in poses]


def rotate_camera(pose, angle_deg: float, axis) -> tuple[np.ndarray, np.ndarray]:
    """Rotate a camera about its own centre by ``angle_deg``: cam_from_world' = Rd * cam_from_world."""
    Rd = Rotation.from_rotvec(np.radians(angle_deg) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    R, t = pose
    return Rd @ R, Rd @ t


def n_pairs(n: int) -> int:
    return n * (n - 1) // 2


# ----------------------------------------------------------------------------- pose_auc


def test_pose_auc_known_curves():
    assert pose_auc([0.0] * 7, [1, 5]) == [100.0, 100.0]
    assert pose_auc([math.inf] * 3, [1, 5]) == [0.0, 0.0]
    assert pose_auc([], [1]) == [0.0]
    # k exact pairs out of n: the recall is k/n everywhere.
    assert pose_auc([0.0, 0.0, 0.0, math.inf, math.nan], [3]) == pytest.approx([60.0])
    # one error e below t: the curve rises linearly from (0, 0) to (e, 1), then holds at 1.
    e, t = 2.0, 5.0
    assert pose_auc([e], [t]) == pytest.approx([100.0 * (e / 2 + (t - e)) / t])
    # an error above the threshold never counts
    assert pose_auc([6.0], [5.0]) == [0.0]
    # thresholds are returned in the order given
    a = pose_auc([0.5, 1.5, 4.0, 12.0], [20, 1, 5])
    assert a[1] < a[2] < a[0]
    with pytest.raises(ValueError):
        pose_auc([1.0], [0.0])


# ----------------------------------------------------------------------------- pose errors


def test_similarity_transformed_model_has_zero_error_and_names_matter_not_ids():
    gt_poses = random_poses(len(NAMES))
    gt = build(gt_poses, NAMES)
    Rs = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    est_poses = similarity(gt_poses, 3.7, Rs, np.array([5.0, -2.0, 9.0]))
    # Different image ids and insertion order: images are matched by name.
    order = [3, 0, 4, 2, 1]
    est = build([est_poses[i] for i in order], [NAMES[i] for i in order], ids=[10, 11, 12, 13, 14])
    errs = relative_pose_errors(est, gt)
    assert len(errs) == n_pairs(len(NAMES))
    assert all(a < b for a, b in errs)
    assert max(errs.values()) < 1e-5
    assert pose_auc(errs.values(), [1]) == pytest.approx([100.0])


@pytest.mark.parametrize("theta", [0.7, 4.0, 25.0])
def test_rotated_camera_gives_its_angle_on_its_pairs(theta):
    gt_poses = random_poses(4, seed=3)
    est_poses = list(gt_poses)
    k = 2
    est_poses[k] = rotate_camera(gt_poses[k], theta, axis=[0.3, -1.0, 0.5])
    names = NAMES[:4]
    errs = relative_pose_errors(build(est_poses, names), build(gt_poses, names))
    for (a, b), e in errs.items():
        if names[k] in (a, b):
            assert e == pytest.approx(theta, abs=1e-6)  # rotation error exactly theta
        else:
            assert e == pytest.approx(0.0, abs=1e-6)
    # 6 pairs: 3 exact, 3 at theta. Recall r0 = 1/2 up to 0, 1 from theta on.
    M, r0 = 6, 0.5
    for t in (1.0, 3.0, 5.0, 10.0, 20.0):
        if t <= theta:
            expected = 100.0 * r0
        else:  # trapezoid from (0, r0) to (theta, r0 + 1/M), then recall 1 up to t
            expected = 100.0 * (theta * (2 * r0 + 1 / M) / 2 + (t - theta)) / t
        assert pose_auc(errs.values(), [t])[0] == pytest.approx(expected)


def test_aligned_pose_errors_find_the_one_misplaced_and_the_one_turned_camera():
    """Also on centres along a line, where only the orientations fix the rotation about it."""
    n = 12
    gt_poses = random_poses(n, seed=5)
    names = [f"v{i:02d}.png" for i in range(n)]
    Rs = Rotation.from_euler("xyz", [-20, 70, 15], degrees=True).as_matrix()
    s = 0.5  # the model is half the reference's size, in another frame
    est_poses = similarity(gt_poses, s, Rs, np.array([1.0, 2.0, -3.0]))
    exact = aligned_pose_errors(build(est_poses, names), build(gt_poses, names))
    assert set(exact) == set(names)
    assert max(max(v) for v in exact.values()) < 1e-6
    # camera 3 turned 9 degrees about its centre: the mean rotation moves by ~1/12 of that, camera 3 stands out
    est_poses[3] = rotate_camera(est_poses[3], 9.0, axis=[1.0, 0.2, -0.4])
    errs = aligned_pose_errors(build(est_poses, names), build(gt_poses, names))
    others = max(v[1] for k, v in errs.items() if k != "v03.png")
    assert errs["v03.png"][1] == pytest.approx(9.0 - others, abs=0.05) and 0.5 < others < 1.0
    # camera 7 (alone) moved 3 model units (6 reference units): the fit leaves it out, the rest stay exact
    est_poses = similarity(gt_poses, s, Rs, np.array([1.0, 2.0, -3.0]))
    R7, t7 = est_poses[7]
    est_poses[7] = (R7, t7 - R7 @ np.array([3.0, 0.0, 0.0]))
    centre = {k: v[0] for k, v in aligned_pose_errors(build(est_poses, names), build(gt_poses, names)).items()}
    assert centre["v07.png"] == pytest.approx(6.0, abs=1e-6)
    assert max(v for k, v in centre.items() if k != "v07.png") < 1e-6
    assert aligned_pose_errors(build(est_poses[:2], names[:2]), build(gt_poses, names)) is None
    # a walk along a line (centres on the x axis, any orientation): still exact
    line = [(R, -R @ np.array([0.25 * k, 0.0, 0.0])) for k, (R, _) in enumerate(random_poses(n, seed=8))]
    moved = similarity(line, 2.0, Rs, np.array([0.0, 4.0, 1.0]))
    assert max(max(v) for v in aligned_pose_errors(build(moved, names), build(line, names)).values()) < 1e-6


@pytest.mark.parametrize("phi", [2.0, 7.0, 60.0])
def test_translation_direction_error(phi):
    """Camera 0 at the origin; camera 1's centre turned by phi about camera 0: error phi."""
    R1 = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    c1 = np.array([1.0, 0.0, 0.2])
    turn = Rotation.from_rotvec(np.radians(phi) * np.cross(c1, [0, 1, 0]) / np.linalg.norm(np.cross(c1, [0, 1, 0])))
    c1_est = 4.0 * turn.apply(c1)  # another scale too: only the direction counts
    gt = build([(np.eye(3), np.zeros(3)), (R1, -R1 @ c1)], NAMES[:2])
    est = build([(np.eye(3), np.zeros(3)), (R1, -R1 @ c1_est)], NAMES[:2])
    errs = relative_pose_errors(est, gt)
    assert errs[(NAMES[0], NAMES[1])] == pytest.approx(phi, abs=1e-6)
    # The opposite direction is 180 degrees off (no sign folding: SfM fixes the sign).
    flipped = build([(np.eye(3), np.zeros(3)), (R1, R1 @ c1)], NAMES[:2])
    assert relative_pose_errors(flipped, gt)[(NAMES[0], NAMES[1])] == pytest.approx(180.0)


def test_unregistered_and_missing_images_count_as_infinite(tmp_path):
    gt_poses = random_poses(len(NAMES), seed=5)
    gt = build(gt_poses, NAMES)
    # d.png present but not registered; sub/e.png absent from the model.
    est = build(gt_poses[:4], NAMES[:4], unregistered=("d.png",))
    errs = relative_pose_errors(est, gt)
    inf_pairs = {p for p, e in errs.items() if math.isinf(e)}
    assert inf_pairs == {p for p in errs if "d.png" in p or "sub/e.png" in p}
    assert len(inf_pairs) == n_pairs(5) - n_pairs(3)  # only a, b, c pairs are measurable
    assert pose_auc(errs.values(), [5]) == pytest.approx([100.0 * 3 / 10])

    # Through files: registered count is out of the GT's image count.
    gt_dir, est_dir = tmp_path / "gt", tmp_path / "est"
    gt_dir.mkdir()
    est_dir.mkdir()
    gt.write_text(str(gt_dir))
    est.write_binary(str(est_dir))
    m = evaluate_model(est_dir, gt_dir)
    assert m["num_registered"] == 3 and m["num_images"] == 5 and m["num_pairs"] == 10
    assert m["auc"]["1"] == pytest.approx(30.0) and m["auc"]["20"] == pytest.approx(30.0)
    assert math.isinf(m["median_error"])
    on_disk = json.loads((est_dir / "metrics.json").read_text())
    assert on_disk["auc"]["5"] == pytest.approx(30.0)
    assert on_disk["median_error"] == "inf"
    nulls = [p for p in on_disk["pair_errors"] if p[2] is None]
    assert len(nulls) == 7


# ----------------------------------------------------------------------------- files and CLI


def _output_folder(root: Path, rec: pycolmap.Reconstruction, timings: dict) -> Path:
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    rec.write_binary(str(sparse))
    rec.write_text(str(sparse))
    (root / "timings.json").write_text(json.dumps(timings))
    return root


def test_cli_evaluate_and_compare(tmp_path, capsys):
    gt_poses = random_poses(len(NAMES), seed=11)
    gt_dir = tmp_path / "gt"
    gt_dir.mkdir()
    build(gt_poses, NAMES).write_text(str(gt_dir))
    good_poses = list(gt_poses)
    good_poses[1] = rotate_camera(gt_poses[1], 2.0, [1, 0, 0])  # 4 pairs at 2 degrees
    good = _output_folder(tmp_path / "good", build(good_poses, NAMES), {"mapping": 1.5, "total": 2.0})
    bad = _output_folder(tmp_path / "bad", build(gt_poses[:3], NAMES[:3]), {"mapping": 0.5})

    capsys.readouterr()
    assert main(["evaluate", "--input_path", str(good), "--reference_model", str(gt_dir)]) == 0
    out = capsys.readouterr().out
    assert "AUC@5 (%)" in out and "5/5" in out and "time mapping (s)" in out
    m = json.loads((good / "metrics.json").read_text())  # beside the output folder's sparse/
    six_exact_four_at_2 = 100.0 * (2.0 * (2 * 0.6 + 0.1) / 2 + 3.0) / 5.0
    assert m["auc"]["5"] == pytest.approx(six_exact_four_at_2)
    assert m["auc"]["1"] == pytest.approx(60.0)
    assert m["timings"] == {"mapping": 1.5, "total": 2.0}

    target = tmp_path / "m.json"
    assert main(["evaluate", "--input_path", str(bad / "sparse" / "0"), "--output_path", str(target)]) == 0
    m = json.loads(target.read_text())
    assert "auc" not in m and m["num_registered"] == 3

    capsys.readouterr()
    assert main(["compare", "--input_path", str(good), "--input_path2", str(bad),
                 "--reference_model", str(gt_dir), "--output_path", str(tmp_path / "cmp.json")]) == 0
    out = capsys.readouterr().out
    header = out.splitlines()[0].split()
    assert header == ["metric", "good", "bad"]
    reg = next(ln for ln in out.splitlines() if ln.startswith("registered")).split()
    assert reg[1:] == ["5/5", "3/5"]
    cmp = json.loads((tmp_path / "cmp.json").read_text())
    assert cmp["metrics"]["bad"]["auc"]["5"] == pytest.approx(30.0)
    # the compare table lists a stage only one model timed with "-" for the other
    total = next(ln for ln in out.splitlines() if ln.startswith("time total")).split()
    assert total[-2:] == ["2.0", "-"]


def test_compare_models_api_and_table(tmp_path):
    gt_poses = random_poses(4, seed=2)
    gt = build(gt_poses, NAMES[:4])
    est = build(gt_poses[1:], NAMES[1:4])  # a.png missing: 3 of 6 pairs infinite
    paths = []
    for parent, rec in (("x", gt), ("y", est)):
        d = tmp_path / parent / "model"
        d.mkdir(parents=True)
        rec.write_binary(str(d))
        paths.append(d)
    res = compare_models(paths, reference_path=paths[0])
    assert res["labels"] == ["model", "model#2"]  # same folder names made unique
    assert res["metrics"]["model"]["auc"]["1"] == pytest.approx(100.0)
    assert res["metrics"]["model#2"]["auc"]["1"] == pytest.approx(50.0)
    assert not (paths[0] / "metrics.json").exists()  # compare writes no per-model files
    table = format_table(res).splitlines()
    assert table[0].split() == ["metric", "model", "model#2"]
    assert next(r for r in table if r.startswith("registered")).split()[1:] == ["4/4", "3/4"]
    # a list of metric dicts with given labels; a single dict
    cols = [res["metrics"]["model"], res["metrics"]["model#2"]]
    assert format_table(cols, ["A", "B"]).splitlines()[0].split() == ["metric", "A", "B"]
    assert "AUC@20 (%)" in format_table(cols[1])


def test_bad_inputs(tmp_path, capsys):
    capsys.readouterr()
    missing = tmp_path / "nope"
    assert main(["evaluate", "--input_path", str(missing)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln]
    assert len(err) == 1 and str(missing) in err[0] and "does not exist" in err[0]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["evaluate", "--input_path", str(empty)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln]
    assert len(err) == 1 and "holds no COLMAP model" in err[0]
    broken = tmp_path / "broken"
    broken.mkdir()
    for n in ("cameras", "images", "points3D"):
        (broken / f"{n}.bin").write_bytes(b"\x01\x02")
    with pytest.raises(SemSfmError, match="cannot read the COLMAP model"):
        evaluate_model(broken)
