"""Scale benchmark: ``sem-sfm reconstruct`` with retrieval pairs on 50, 100 and 200 images of one long capture.

    python pipelines/bench_scale.py [--sizes 50,100,200] [--quick] [--work DIR] [--size 384x288]
        [--num_neighbours 10] [--mapper MODE] [--no-sift] [--ray_workers 1,2] [--ray_pairs 40] [--json PATH]

The scene (rendered at run time into ``WORK/scene``, never committed; reused by a later run with
the same settings): a street of the project's scene generator (:func:`sem_sfm.scenes.generate.make_street`,
facades on both sides, furniture, sky), walked along by a camera at eye height that looks across the
street at the far facades, one view every ``--spacing`` metres, yawing slowly by up to 20 degrees
either way, as a person filming a long street front does. Run ``N`` takes the first ``N`` views,
so the views are equally dense in every run and only the path gets longer; retrieval neighbours
are then the views just before and after (see :func:`neighbour_spread`). The exact ground truth
(the rendered poses) of each run's views is written as a COLMAP model beside it.

Each run is ``sem-sfm reconstruct IMAGES OUT --pairs retrieval --num_neighbours K --reference_model GT``
(plus ``--mapper`` when given and when reconstruct accepts it, otherwise reconstruct's default, and
``--reconstruct_args``; the other settings are reconstruct's defaults), in
a child process of its own, through the real command line (:func:`sem_sfm.cli.main`). Per-stage
peak RSS: the child wraps the stage runner of :mod:`sem_sfm.reconstruct` (``_Stages.run``, not
edited) so that before each stage it resets the process's peak RSS (``5 > /proc/self/clear_refs``,
Linux) and after it reads ``VmHWM``: the figure is the whole process's peak *during that stage*
(what earlier stages left loaded, such as torch and SEM, included; the RSS at the stage's start
is reported beside it, and the acceptance line gives the tracks stage's ratio both ways). Time per image: the run's
wall time / N. With ``--sift`` (the default) each run also reconstructs with COLMAP SIFT on the same pairs
(``--with-sift``: its own stage after SEM's), reported beside SEM: registered, AUC@5 and its stage's time per
image; SEM's time per image is the child's wall time less that stage.

Then ``sem-sfm match`` on the first ``--ray_pairs`` pairs of the smallest run, in-process and with
``--executor ray --num_workers W`` (W in ``--ray_workers``), each in its own output file, timed (pairs
per second); the Ray runs' matches are checked to equal the in-process run's bit for bit
(``--ray_only`` runs this part again on a finished run).

Prints one table and writes ``WORK/bench_scale.json``. Acceptance (issue 18): the largest run
registers >= 95 % of its images; its time per image is <= 1.3x that of the smallest; its tracks
stage's peak RSS is <= 2x that of the smallest.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCENE_SEED = 7
TRACKS_STAGE = "tracks"


# ----------------------------------------------------------------------------- the scene


def street_views(layout, n: int, size: tuple[int, int], spacing: float, hfov: float = 65.0,
                 rng: np.random.Generator | None = None) -> list[dict]:
    """``n`` views along the street of ``layout`` (a :func:`make_street` layout, street along x):
    eye 1.6 m high near one side, looking across at the far facades (+y), one view every
    ``spacing`` metres from the street's start, yawing by up to 20 degrees (a slow sine over ~60
    views) and pitching up 4 degrees. Each view: ``name``, ``K`` (pixel-centre), ``size``,
    ``cam_from_world``."""
    from sem_sfm.scenes.cameras import intrinsics, look_at

    rng = rng or np.random.default_rng(0)
    K = intrinsics(size, hfov)
    x0, y0 = float(layout.eye_lo[0]) + 1.0, float(layout.eye_lo[1]) + 0.5
    views = []
    for i in range(n):
        yaw = np.radians(20.0) * np.sin(2 * np.pi * i / 60.0)
        eye = np.array([x0 + i * spacing, y0 + rng.uniform(-0.1, 0.1), 1.6 + rng.uniform(-0.05, 0.05)])
        d = np.array([np.sin(yaw), np.cos(yaw), np.tan(np.radians(4.0))])
        views.append({"name": f"view_{i:04d}.png", "K": K, "size": size,
                      "cam_from_world": look_at(eye, eye + d, roll=np.radians(rng.uniform(-2, 2)))})
    return views


def street_layout(n: int, spacing: float, seed: int = SCENE_SEED):
    """The first street (seeds ``seed``, ``seed + 1``, ...) long enough for ``n`` views ``spacing`` apart."""
    from sem_sfm.scenes.generate import make_scene

    for s in range(seed, seed + 200):
        layout = make_scene("street", np.random.default_rng(s))
        if float(layout.eye_hi[0] - layout.eye_lo[0]) - 2.0 >= (n - 1) * spacing:
            return s, layout
    raise SystemExit(f"no street of the generator is {(n - 1) * spacing:.0f} m long: lower --spacing")


def scene_views(n: int, size: tuple[int, int], spacing: float, seed: int = SCENE_SEED):
    """``(seed, layout, views)`` of the benchmark's street of ``n`` views (nothing rendered); ``seed``: the first
    street seed tried (:func:`street_layout`)."""
    seed, layout = street_layout(n, spacing, seed)
    return seed, layout, street_views(layout, n, size, spacing, rng=np.random.default_rng(seed))


def render_scene(folder: Path, n: int, size: tuple[int, int], spacing: float, seed: int = SCENE_SEED) -> list[dict]:
    """Render ``n`` views of the street of :func:`scene_views` (``seed``) into ``folder/images`` (reused when
    ``folder/scene.json`` says the same); returns the views (ground truth)."""
    from tqdm import tqdm

    from sem_sfm.scenes.gt import write_image_png
    from sem_sfm.scenes.render import CameraEffects, RenderConfig, render
    from sem_sfm.scenes.textures import TextureBank

    seed, layout, views = scene_views(n, size, spacing, seed)
    meta = {"generator": "street", "seed": seed, "n": n, "size": list(size), "spacing": spacing}
    info = folder / "scene.json"
    if info.is_file() and json.loads(info.read_text()) == meta and all(
            (folder / "images" / v["name"]).is_file() and depth_file(folder, v["name"]).is_file() for v in views):
        return views
    if folder.exists():
        shutil.rmtree(folder)
    (folder / "images").mkdir(parents=True)
    (folder / "depth").mkdir()
    bank = TextureBank(size=1024, cache=64)
    for v in tqdm(views, desc="render street", unit="view"):
        img, depth = render(layout.scene, bank, v["K"], v["cam_from_world"], size, CameraEffects.none(),
                            RenderConfig())
        write_image_png(folder / "images" / v["name"], img)
        np.save(depth_file(folder, v["name"]), depth)
    info.write_text(json.dumps(meta, indent=2) + "\n")
    return views


def depth_file(scene: Path, name: str) -> Path:
    """The rendered z-depth of view ``name`` (``(H, W)`` float32 metres, 0 = sky)."""
    return scene / "depth" / (Path(name).stem + ".npy")


def verified_against_truth(database_path: Path, scene: Path, views: list[dict], max_error: float = 3.0) -> dict | None:
    """The verified pairs of a COLMAP database of the street against the exact correspondences (rendered depth):
    a verified inlier is wrong when the point it starts from in the pair's first image is not seen in the second
    (sky, occluded, out of view) or is seen more than ``max_error`` pixels from where it was matched
    (:func:`sem_sfm.scenes.gt.correspond`). Returns the verified pairs and inliers, the share of wrong inliers,
    the pairs with a majority of them wrong and the largest of those (``[name0, name1, inliers, wrong share]``).
    This is what repeated structure does: identical facades give matches that agree with the epipolar geometry
    (COLMAP's verification and the re-check) and not with the scene. ``None`` when there is no database."""
    from sem_sfm.mapping import _verified_pairs
    from sem_sfm.scenes.gt import correspond, relative_pose

    if not database_path.is_file():
        return None
    by_name = {v["name"]: v for v in views}
    pairs, names, kps = _verified_pairs(database_path, 1)
    depth: dict[str, np.ndarray] = {}
    n_in = n_wrong = 0
    bad = []
    for (i, j), m in pairs.items():
        a, b = names[i], names[j]
        for n in (a, b):
            if n not in depth:
                depth[n] = np.load(depth_file(scene, n))
        x0 = kps[i][m[:, 0]] - 0.5  # COLMAP's pixel corner -> the renderer's pixel centre
        x1 = kps[j][m[:, 1]] - 0.5
        va, vb = by_name[a], by_name[b]
        p1, ok = correspond(x0, depth[a], depth[b], va["K"], vb["K"],
                            relative_pose(va["cam_from_world"], vb["cam_from_world"]))
        wrong = ~ok | (np.linalg.norm(np.where(ok[:, None], p1, 0.0) - x1, axis=1) > max_error)
        n_in += len(m)
        n_wrong += int(wrong.sum())
        if wrong.mean() > 0.5:
            bad.append([a, b, int(len(m)), round(float(wrong.mean()), 3)])
    bad.sort(key=lambda r: -r[2])
    return {"pairs": len(pairs), "inliers": n_in, "wrong_inlier_share": round(n_wrong / max(n_in, 1), 4),
            "wrong_pairs": len(bad), "largest_wrong_pairs": bad[:10], "max_error_px": max_error}


def subset(scene: Path, views: list[dict], n: int, folder: Path) -> tuple[Path, Path]:
    """``folder/images`` (links to the first ``n`` views) and ``folder/gt`` (their exact poses)."""
    from sem_sfm.scenes.gt import write_colmap_text

    images = folder / "images"
    if images.exists():
        shutil.rmtree(images)
    images.mkdir(parents=True)
    for v in views[:n]:
        (images / v["name"]).symlink_to((scene / "images" / v["name"]).resolve())
    gt = write_colmap_text(folder / "gt", views[:n])
    return images, gt


def neighbour_spread(pairs_path: Path) -> dict:
    """How local the retrieval pairs are: view-index distance of each pair (views are numbered
    along the path), median and 95th percentile."""
    d = []
    for line in pairs_path.read_text().splitlines():
        a, b = line.split()[:2]
        d.append(abs(int(Path(a).stem.split("_")[1]) - int(Path(b).stem.split("_")[1])))
    d = np.asarray(d)
    return {"pairs": int(len(d)), "median_index_distance": float(np.median(d)),
            "p95_index_distance": float(np.percentile(d, 95))}


# ----------------------------------------------------------------------------- one reconstruct run


def _hwm_kb() -> tuple[int, int]:
    f = {ln.split(":")[0]: int(ln.split()[1]) for ln in Path("/proc/self/status").read_text().splitlines()
         if ln.startswith(("VmRSS", "VmHWM"))}
    return f["VmRSS"], f["VmHWM"]


def _child(record: Path, argv: list[str]) -> int:
    """In the child: ``sem-sfm`` ``argv`` with every reconstruct stage's peak RSS recorded."""
    from sem_sfm import reconstruct as R
    from sem_sfm.cli import main

    stages: list[dict] = []
    run = R._Stages.run

    def measured(self, name, key, fn, *a, **k):
        Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
        rss0, _ = _hwm_kb()
        t0 = time.perf_counter()
        try:
            return run(self, name, key, fn, *a, **k)
        finally:
            _, hwm = _hwm_kb()
            stages.append({"stage": name, "seconds": time.perf_counter() - t0,
                           "rss_start_mb": rss0 / 1024, "peak_rss_mb": hwm / 1024})
            record.write_text(json.dumps(stages, indent=1))

    R._Stages.run = measured
    return main(argv)


def pose_summary(model: str | Path | None, gt: Path, spacing: float) -> dict | None:
    """Where a model is wrong: its poses aligned to the exact ones by a similarity
    (:func:`sem_sfm.evaluate.aligned_pose_errors`): camera-centre errors in metres (median, p95, max),
    rotation errors in degrees (median, p95), and the views whose centre is off by more than 4 ``spacing``
    (the distance between consecutive views; 1 m at 0.25 m). ``None`` without a model."""
    from sem_sfm.evaluate import aligned_pose_errors

    if not model or not Path(model).exists():
        return None
    errs = aligned_pose_errors(model, gt)
    if not errs:
        return None
    c = np.array([v[0] for v in errs.values()])
    r = np.array([v[1] for v in errs.values()])
    far = sorted(n for n, v in errs.items() if v[0] > 4 * spacing)
    return {"median_centre_error_m": float(np.median(c)), "p95_centre_error_m": float(np.percentile(c, 95)),
            "max_centre_error_m": float(c.max()), "median_rotation_error_deg": float(np.median(r)),
            "p95_rotation_error_deg": float(np.percentile(r, 95)), "spacing_m": spacing,
            "views_off_by_4_spacings": far}


def add_pose_summaries(run: dict, metrics: dict, gt: Path, spacing: float) -> None:
    """``run["poses"]`` (SEM) and ``run["sift"]["poses"]``, from the models that ``metrics`` (the ``metrics`` of
    the run's ``reconstruct.json``) names."""
    run["poses"] = pose_summary((metrics.get("SEM") or {}).get("model"), gt, spacing)
    if run.get("sift") is not None:
        run["sift"]["poses"] = pose_summary((metrics.get("SIFT") or {}).get("model"), gt, spacing)


def reconstruct_run(images: Path, gt: Path, out: Path, args) -> dict:
    cmd = ["reconstruct", str(images), str(out), "--pairs", "retrieval", "--num_neighbours", str(args.num_neighbours),
           "--reference_model", str(gt), "--resize_max", str(max(args.size)), "--num_threads", str(args.num_threads)]
    if args.mapper:
        cmd += ["--mapper", args.mapper]
    if args.sift:
        cmd += ["--with-sift"]
    cmd += args.reconstruct_args.split()
    if out.exists():
        shutil.rmtree(out)
    record = out.with_name(out.name + ".stages.json")
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, __file__, "--_child", str(record), "--", *cmd], cwd=REPO,
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"reconstruct failed ({' '.join(cmd)}):\n{res.stderr[-4000:]}")
    summary = json.loads((out / "reconstruct.json").read_text())
    m = summary["metrics"]["SEM"]
    stages = json.loads(record.read_text())
    sift = None
    if args.sift:
        ms = summary["metrics"].get("SIFT") or {}
        sift_s = sum(s["seconds"] for s in stages if s["stage"] == "sift")
        sift = {"num_registered": int(ms.get("num_registered", 0)), "num_images": m["num_images"],
                "auc5": (ms.get("auc") or {}).get("5"), "seconds": sift_s}
        stages = [s for s in stages if s["stage"] != "sift"]
    # SEM's wall time: the child's, less the SIFT baseline's stage (it runs after SEM's stages)
    sem_wall = wall - (sift["seconds"] if sift else 0.0)
    run = {"wall_seconds": sem_wall, "child_wall_seconds": wall, "stages": stages, "num_images": m["num_images"],
           "num_registered": m["num_registered"], "auc5": m.get("auc", {}).get("5"),
           "mapper": (summary.get("config", {}).get("map") or {}).get("mapper"),
           "retrieval": neighbour_spread(out / "pairs.txt"), "sift": sift}
    add_pose_summaries(run, summary["metrics"], gt, args.spacing)
    add_pair_truth(run, out, args)
    return run


def add_pair_truth(run: dict, out: Path, args) -> None:
    """``run["pairs_truth"]`` (SEM's verified pairs against the exact correspondences), ``run["support"]`` (SEM's
    model against its verified pairs: ``config.json``'s ``support``) and the same for SIFT."""
    views = getattr(args, "views", None)
    if views is None:
        return
    scene = args.work / "scene"
    run["pairs_truth"] = verified_against_truth(out / "database.db", scene, views)
    run["support"] = _support(out / "sem" / "config.json")
    if run.get("sift") is not None:
        run["sift"]["pairs_truth"] = verified_against_truth(out / "sift" / "database.db", scene, views)
        run["sift"]["support"] = _support(out / "sift" / "config.json")


def _support(config_json: Path) -> dict | None:
    try:
        sup = json.loads(config_json.read_text()).get("support")
    except (OSError, ValueError):
        return None
    return {k: v for k, v in sup.items() if k != "unexplained"} if sup else None


def mapper_accepted(mapper: str) -> bool:
    res = subprocess.run([sys.executable, "-m", "sem_sfm", "reconstruct", "--help"], capture_output=True, text=True,
                         cwd=REPO)
    text = res.stdout.replace("\n", " ")
    return "--mapper" in text and mapper in text.split("--mapper", 1)[1][:300]


# ----------------------------------------------------------------------------- Ray matching


def ray_matching(images: Path, pairs_path: Path, work: Path, workers: list[int], n_pairs: int, args) -> list[dict]:
    """``sem-sfm match`` on the first ``n_pairs`` pairs of ``pairs_path``: in-process first (the reference), then
    with ``--executor ray --num_workers W`` for each W in ``workers``, each into its own file, timed. A Ray
    run is "same" when every pair's raw matches equal the in-process run's bit for bit.

    The reference is a standalone run on the same pairs (what the default-suite test checks), not the
    reconstruction's own match stage: that stage's matches of the whole list differ from a standalone run's in
    the last bits of some pairs in one run (up to 3e-5 px, session 9; none in session 11; the cause is not
    found)."""
    from sem_sfm import h5io

    lines = pairs_path.read_text().splitlines()[:n_pairs]
    sub = work / "ray_pairs.txt"
    sub.write_text("\n".join(lines) + "\n")
    rows = []
    reference = None
    for w in [0, *workers]:  # 0: in-process
        out = work / (f"ray_{w}.h5" if w else "ray_in_process.h5")
        out.unlink(missing_ok=True)
        cmd = [sys.executable, "-m", "sem_sfm", "match", "--image_path", str(images), "--pairs_path", str(sub),
               "--output_path", str(out), "--resize_max", str(max(args.size)), "--num_threads", str(args.num_threads)]
        if w:
            cmd += ["--executor", "ray", "--num_workers", str(w)]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        sec = time.perf_counter() - t0
        if res.returncode != 0:
            rows.append({"workers": w, "error": res.stderr.strip().splitlines()[-1] if res.stderr.strip() else "?"})
            continue
        row = {"workers": w, "pairs": len(lines), "seconds": sec, "pairs_per_second": len(lines) / sec}
        if not w:
            reference = out
        elif reference is not None:
            row["same_as_in_process"] = bool(all(
                all(np.array_equal(a, b) for a, b in zip(h5io.read_raw_matches(out, *ln.split()[:2]),
                                                         h5io.read_raw_matches(reference, *ln.split()[:2])))
                for ln in lines))
        rows.append(row)
    return rows


def ray_lines(ray: list[dict]) -> list[str]:
    """The report's lines for :func:`ray_matching`'s rows (rows of older runs have no in-process row)."""
    lines = []
    for r in ray:
        who = "in-process" if r["workers"] == 0 else f"Ray, {r['workers']} worker(s)"
        if "error" in r:
            lines.append(f"  {who}: failed: {r['error']}")
            continue
        same = "" if "same_as_in_process" not in r else f", same as in-process: {r['same_as_in_process']}"
        lines.append(f"  {who}: {r['pairs']} pairs in {r['seconds']:.1f} s ({r['pairs_per_second']:.2f} pairs/s)"
                     f"{same}")
    return lines


# ----------------------------------------------------------------------------- report


def _stage(run: dict, name: str) -> dict | None:
    got = [s for s in run["stages"] if s["stage"] == name]
    return got[-1] if got else None


def _above(s: dict) -> float:
    return s["peak_rss_mb"] - s["rss_start_mb"]


def report(runs: dict[int, dict], ray: list[dict]) -> str:
    sizes = sorted(runs)
    names = []
    for n in sizes:
        for s in runs[n]["stages"]:
            if s["stage"] not in names:
                names.append(s["stage"])
    with_sift = any(runs[n].get("sift") for n in sizes)
    lines = [("" if not with_sift else f"{'':>6} {'SEM':-^24}  {'':>28}  {'SIFT (same pairs)':-^26}"),
             f"{'images':>6} {'registered':>10} {'AUC@5':>6} {'s/image':>8} {'pairs':>6} {'nb dist':>7}  {'mapper':<12}"
             + (f"  {'registered':>10} {'AUC@5':>6} {'s/image':>8}" if with_sift else "")]
    if not with_sift:
        lines.pop(0)
    for n in sizes:
        r = runs[n]
        auc = f"{r['auc5']:.1f}" if r["auc5"] is not None else "-"
        row = (f"{n:>6} {r['num_registered']:>4}/{r['num_images']:<5} {auc:>6} {r['wall_seconds'] / n:>8.2f} "
               f"{r['retrieval']['pairs']:>6} {r['retrieval']['median_index_distance']:>7.1f}  {r['mapper']:<12}")
        sf = r.get("sift")
        if sf:
            sauc = f"{sf['auc5']:.1f}" if sf["auc5"] is not None else "-"
            row += f"  {sf['num_registered']:>4}/{sf['num_images']:<5} {sauc:>6} {sf['seconds'] / n:>8.2f}"
        lines.append(row.rstrip())
    if with_sift:
        lines.append("s/image: SEM's stages (the child's wall time less the SIFT stage), SIFT's stage alone")
    if any(runs[n].get("poses") for n in sizes):
        lines.append("")
        lines.append("poses aligned to the exact ones (sem_sfm.evaluate.aligned_pose_errors): centre error median / "
                     "p95 / max (m),")
        lines.append("rotation error median / p95 (deg), views whose centre is off by more than 4 view spacings")
        for n in sizes:
            for label, p in (("SEM", runs[n].get("poses")), ("SIFT", (runs[n].get("sift") or {}).get("poses"))):
                if not p:
                    continue
                far = p["views_off_by_4_spacings"]
                lines.append(f"{n:>6} {label:<5} {p['median_centre_error_m']:6.2f} / {p['p95_centre_error_m']:5.2f} / "
                             f"{p['max_centre_error_m']:5.2f} m   {p['median_rotation_error_deg']:5.2f} / "
                             f"{p['p95_rotation_error_deg']:5.2f} deg   {len(far)}"
                             + (f" ({', '.join(Path(v).stem for v in far[:8])}{', ...' if len(far) > 8 else ''})"
                                if far else ""))
    if any(runs[n].get("pairs_truth") for n in sizes):
        lines.append("")
        lines.append("verified pairs against the exact correspondences: inliers wrong (> 3 px from the true point or "
                     "not seen), pairs with most")
        lines.append("inliers wrong; the model's support: verified inliers it triangulates together, strong pairs it "
                     "leaves unexplained")
        for n in sizes:
            for label, r in (("SEM", runs[n]), ("SIFT", runs[n].get("sift") or {})):
                t, sup = r.get("pairs_truth"), r.get("support")
                if not t:
                    continue
                row = (f"{n:>6} {label:<5} {t['inliers']:>8} inliers of {t['pairs']:>5} pairs, "
                       f"{100 * t['wrong_inlier_share']:5.1f} % wrong, {t['wrong_pairs']:>4} wrong pairs")
                if sup and sup.get("share_in_3d") is not None:
                    row += f";  {100 * sup['share_in_3d']:5.1f} % in 3D, {sup['unexplained_pairs']:>3} unexplained"
                lines.append(row)
    lines.append("")
    lines.append("per stage: seconds / peak RSS MB (RSS at the stage's start MB)")
    lines.append(f"{'stage':<12}" + "".join(f"{n:>26}" for n in sizes))
    for name in names:
        cells = []
        for n in sizes:
            s = _stage(runs[n], name)
            cells.append(f"{s['seconds']:8.1f} s {s['peak_rss_mb']:7.0f} ({s['rss_start_mb']:5.0f})" if s else "-")
        lines.append(f"{name:<12}" + "".join(f"{c:>26}" for c in cells))
    if ray:
        lines.append("")
        lines.append("matching the first pairs of the smallest run (sem-sfm match; Ray: --executor ray):")
        lines += ray_lines(ray)
    lo, hi = runs[sizes[0]], runs[sizes[-1]]
    t_lo, t_hi = _stage(lo, TRACKS_STAGE), _stage(hi, TRACKS_STAGE)
    lines.append("")
    lines.append(f"acceptance ({sizes[-1]} vs {sizes[0]} images): "
                 f"registered {hi['num_registered'] / hi['num_images']:.1%} "
                 f"(>= 95%); time per image x{(hi['wall_seconds'] / sizes[-1]) / (lo['wall_seconds'] / sizes[0]):.2f} "
                 f"(<= 1.3)" + (f"; tracks peak RSS x{t_hi['peak_rss_mb'] / t_lo['peak_rss_mb']:.2f} (<= 2), "
                                f"its part above the stage's start x{_above(t_hi) / max(_above(t_lo), 1e-9):.2f} "
                                f"({_above(t_lo):.0f} -> {_above(t_hi):.0f} MB)" if t_lo and t_hi else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="50,100,200", help="numbers of images, comma-separated")
    ap.add_argument("--quick", action="store_true", help="a check that the benchmark works: sizes 12,24, 6 Ray pairs")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sem_sfm_bench_scale"), help="scene, runs and results")
    ap.add_argument("--size", default="384x288", help="rendered image size WxH (SEM matches them at this size)")
    ap.add_argument("--spacing", type=float, default=0.25, help="metres between consecutive views")
    ap.add_argument("--scene_views", type=int, default=0,
                    help="views to render (default: the largest size); a run of smaller sizes on the street of a "
                         "larger one reuses its rendering")
    ap.add_argument("--num_neighbours", type=int, default=10, help="retrieval pairs per image")
    ap.add_argument("--mapper", help="passed to reconstruct --mapper when it accepts it (default: reconstruct's own)")
    ap.add_argument("--reconstruct_args", default="", help="more options for reconstruct, e.g. '--refine off'")
    ap.add_argument("--sift", action=argparse.BooleanOptionalAction, default=True,
                    help="also reconstruct each run with COLMAP SIFT on the same pairs (reconstruct --with-sift) and "
                         "report it beside SEM; SEM's time per image excludes it (default: on)")
    ap.add_argument("--num_threads", type=int, default=0, help="CPU threads for SEM (0 = torch's default)")
    ap.add_argument("--ray_workers", default="1,2", help="Ray workers to match with, comma-separated ('' = skip)")
    ap.add_argument("--ray_pairs", type=int, default=40, help="pairs of the smallest run matched with Ray")
    ap.add_argument("--json", type=Path, help="results file (default WORK/bench_scale.json)")
    ap.add_argument("--report_only", action="store_true",
                    help="print the report of the finished run in WORK (its bench_scale.json), the aligned pose errors "
                         "computed again from the models on disk, without running anything")
    ap.add_argument("--ray_only", action="store_true",
                    help="only the Ray matching of a finished run in WORK, again (its in-process reference "
                         "included); its rows replace those in bench_scale.json and the report is printed")
    ap.add_argument("--_child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child:
        return _child(args._child, [a for a in args.rest if a != "--"])
    args.size = tuple(int(x) for x in args.size.lower().split("x"))
    sizes = [12, 24] if args.quick else [int(x) for x in args.sizes.split(",")]
    if args.quick:
        args.ray_pairs = min(args.ray_pairs, 6)
    if args.mapper and not mapper_accepted(args.mapper):
        print(f"reconstruct does not accept --mapper {args.mapper}: using its default", file=sys.stderr)
        args.mapper = None
    work = args.work
    workers = [int(x) for x in args.ray_workers.split(",") if x.strip()]
    if args.ray_only:
        path = args.json or work / "bench_scale.json"
        if not path.is_file():
            raise SystemExit(f"{path}: no finished run (run the benchmark first)")
        saved = json.loads(path.read_text())
        n0 = min(int(k) for k in saved["runs"])
        saved["ray"] = ray_matching(work / f"n{n0}" / "images", work / f"n{n0}" / "out" / "pairs.txt", work,
                                    workers, args.ray_pairs, args)
        path.write_text(json.dumps(saved, indent=2) + "\n")
        print(report({int(k): v for k, v in saved["runs"].items()}, saved["ray"]))
        print(f"wrote {path}")
        return 0
    if args.report_only:
        path = args.json or work / "bench_scale.json"
        if not path.is_file():
            raise SystemExit(f"{path}: no finished run to report (run the benchmark first)")
        saved = json.loads(path.read_text())
        runs = {int(k): v for k, v in saved["runs"].items()}
        meta = json.loads((work / "scene" / "scene.json").read_text())
        if all(depth_file(work / "scene", f"view_{i:04d}.png").is_file() for i in range(meta["n"])):
            args.views = scene_views(meta["n"], tuple(meta["size"]), meta["spacing"])[2]
        for n, r in runs.items():
            metrics = json.loads((work / f"n{n}" / "out" / "reconstruct.json").read_text()).get("metrics", {})
            add_pose_summaries(r, metrics, work / f"n{n}" / "gt", saved.get("spacing", args.spacing))
            add_pair_truth(r, work / f"n{n}" / "out", args)
        print(report(runs, saved.get("ray", [])))
        saved["runs"] = {str(k): v for k, v in runs.items()}
        path.write_text(json.dumps(saved, indent=2) + "\n")
        print(f"wrote {path}")
        return 0
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    views = render_scene(work / "scene", max(max(sizes), args.scene_views), args.size, args.spacing)
    args.views = views
    render_s = time.perf_counter() - t0
    print(f"scene: {len(views)} views of {args.size[0]}x{args.size[1]} in {work / 'scene'} ({render_s:.0f} s)",
          flush=True)
    runs = {}
    for n in sizes:
        images, gt = subset(work / "scene", views, n, work / f"n{n}")
        runs[n] = reconstruct_run(images, gt, work / f"n{n}" / "out", args)
        r = runs[n]
        print(f"{n} images: {r['num_registered']}/{r['num_images']} registered, AUC@5 {r['auc5']}, "
              f"{r['wall_seconds'] / n:.2f} s/image", flush=True)
    ray = []
    if workers:
        n0 = sizes[0]
        ray = ray_matching(work / f"n{n0}" / "images", work / f"n{n0}" / "out" / "pairs.txt", work, workers,
                           args.ray_pairs, args)
    text = report(runs, ray)
    print()
    print(text)
    out = args.json or work / "bench_scale.json"
    out.write_text(json.dumps({"sizes": sizes, "image_size": list(args.size), "spacing": args.spacing,
                               "num_neighbours": args.num_neighbours, "mapper_option": args.mapper,
                               "render_seconds": render_s, "runs": {str(k): v for k, v in runs.items()},
                               "ray": ray, "cpu_count": os.cpu_count()}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
