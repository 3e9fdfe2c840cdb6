"""One command-line convention (issue 19), through the real command line (``sem_sfm.cli``).

- ``reconstruct`` and ``compare`` take their paths positionally or as COLMAP's flags
  (``--image_path`` / ``--output_path``), in any mix; a path given both ways with different values,
  or not at all, is an argparse error (exit 2, one clear line).
- No other subcommand has a positional path: they all use the flags.
- ``sem-sfm match --database_path DB --image_path IMAGES`` needs no ``--output_path``, as COLMAP's
  matchers: SEM's cache is kept beside the database (``DB.sem-sfm``) and reused by a re-run.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from sem_sfm.cli import build_parser, main, parse_args

from workflow_scene import get_scene

I, O = Path("some/images"), Path("some/out")


def _sub(name: str):
    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    return sub.choices[name]


def _error(capsys, argv) -> str:
    """``main(argv)`` must stop with argparse's exit 2; returns its error line."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ----------------------------------------------------------------------------- positional or flags


@pytest.mark.parametrize("command", ["reconstruct", "compare"])
def test_positional_and_flag_forms_parse_the_same(command):
    forms = [
        [command, I, O],
        [command, "--image_path", I, "--output_path", O],
        [command, "--output_path", O, "--image_path", I],
        [command, "--image_path", I, O],
        [command, "--output_path", O, I],
        [command, I, "--preset", "fast", O],  # options between the positionals
        [command, I, O, "--image_path", I],  # the same value twice is fine
        [command, "--preset", "fast", "--image_path", str(I) + "/", "--output_path", O],
    ]
    for argv in forms:
        a = parse_args([str(x) for x in argv])
        assert (a.image_path, a.output_path) == (I, O), argv
        assert not [k for k in vars(a) if k.startswith("_flag_")]
    if command == "reconstruct":  # the whole configuration agrees too
        from sem_sfm.reconstruct import conf_from_args

        confs = [conf_from_args(parse_args([str(x) for x in argv + ["--preset", "fast"]])) for argv in forms]
        assert all(c == confs[0] for c in confs)


@pytest.mark.parametrize("command", ["reconstruct", "compare"])
def test_conflicting_or_missing_paths_are_clear_errors(capsys, command):
    line = _error(capsys, [command, I, O, "--image_path", "elsewhere"])
    assert "IMAGE_PATH given twice with different values" in line and "elsewhere" in line
    line = _error(capsys, [command, I, O, "--output_path", "other_out"])
    assert "OUTPUT_PATH given twice" in line
    line = _error(capsys, [command, "--image_path", I, "a", "b"])  # all positional, and a flag that disagrees
    assert "IMAGE_PATH given twice with different values: a (positional) and --image_path" in line
    line = _error(capsys, [command, "--image_path", I, "--output_path", O, "c"])
    assert "unrecognized arguments: c" in line
    line = _error(capsys, [command])
    assert "required: IMAGE_PATH (or --image_path), OUTPUT_PATH (or --output_path)" in line
    line = _error(capsys, [command, "--image_path", I])
    assert "required" in line and "OUTPUT_PATH (or --output_path)" in line
    line = _error(capsys, [command, I, O, "--no_such_flag"])
    assert "unrecognized arguments: --no_such_flag" in line


def test_compare_table_form_keeps_output_path_as_the_json_file(capsys):
    a = parse_args(["compare", "--input_path", "m1", "--input_path2", "m2", "--output_path", "cmp.json"])
    assert a.output_path == Path("cmp.json") and a.image_path is None
    assert "--input_path A --input_path2 B" in _error(capsys, ["compare", "--output_path", O])


def test_no_other_subcommand_takes_positional_paths():
    """COLMAP's convention everywhere: --image_path, --output_path, ... ; positionals only where
    they have a flag twin (reconstruct, compare) or are not folders (match-pair's two image files)."""
    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    allowed = {("match-pair", "image0"), ("match-pair", "image1")}
    for name, sp in sub.choices.items():
        flags = {o for a in sp._actions for o in a.option_strings}
        for a in sp._actions:
            if a.option_strings or a.__class__.__name__ == "_HelpAction":
                continue
            assert (name, a.dest) in allowed or f"--{a.dest}" in flags, (name, a.dest)
            if (name, a.dest) not in allowed:
                assert a.nargs == "?", (name, a.dest)  # the flag alone must be enough


def _featureless(folder: Path) -> Path:
    import cv2

    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "a.png"), np.full((96, 128, 3), 100, np.uint8))
    cv2.imwrite(str(folder / "b.png"), np.full((96, 128, 3), 101, np.uint8))
    return folder


def test_both_forms_run_the_same_reconstruction(tmp_path, capsys):
    """The flag form runs reconstruct; the positional form on the same folder reuses its cache."""
    images = _featureless(tmp_path / "images")
    out = tmp_path / "out"
    capsys.readouterr()
    rc = main(["reconstruct", "--image_path", str(images), "--output_path", str(out), "--num_threads", "1"])
    err = capsys.readouterr().err
    assert rc == 3 and "nothing to reconstruct" in err  # SEM ran; two blank images give no model
    raw = out / "matches_raw.h5"
    stamp = raw.stat().st_mtime_ns
    rc2 = main(["reconstruct", str(images), str(out), "--num_threads", "1"])
    err2 = capsys.readouterr().err
    assert rc2 == 3 and err2.strip().splitlines()[-1] == err.strip().splitlines()[-1]
    assert raw.stat().st_mtime_ns == stamp  # the same run: matching was not redone


# ----------------------------------------------------------------------------- match into a database


SMALL_SEM = ["--resize_max", "192", "--device", "cpu", "--num_threads", "1"]


@pytest.fixture(scope="module")
def five_views(tmp_path_factory) -> Path:
    scene = get_scene(tmp_path_factory, every=1)
    images = tmp_path_factory.mktemp("conv_views") / "images"
    images.mkdir()
    for n in scene["names"][:5]:
        shutil.copy(scene["images"] / n, images / n)
    return images


def test_match_into_database_without_output_path(five_views, tmp_path, capsys, caplog):
    from sem_sfm import h5io
    from sem_sfm.database import create_database, read_keypoints, read_matches
    from sem_sfm.workflow import feature_counts, non_feature_digest, read_database_layout

    db = create_database(five_views, tmp_path / "database.db")
    layout, digest = read_database_layout(db), non_feature_digest(db)
    cache = tmp_path / "database.db.sem-sfm"
    argv = ["match", "--database_path", str(db), "--image_path", str(five_views),
            "--pairs", "sequential", "--overlap", "1", *SMALL_SEM]
    capsys.readouterr()
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert str(cache) in out  # the user is told where SEM's cache is
    for f in ("pairs.txt", "matches_raw.h5", "features.h5", "matches.h5", "match_into_database.json"):
        assert (cache / f).is_file(), f
    assert not list(tmp_path.glob("database.db.bak-*"))  # a database without features needs no backup
    assert read_database_layout(db) == layout and non_feature_digest(db) == digest
    counts = feature_counts(db)
    assert counts["keypoints"] == 5 and counts["matches"] >= 1, counts
    # the database holds exactly the cache's keypoints (+0.5, COLMAP's pixel-corner origin) and matches
    kps = read_keypoints(db)
    for n in h5io.list_features(cache / "features.h5"):
        kp, _ = h5io.read_features(cache / "features.h5", n)
        assert np.allclose(kps[n], kp + 0.5, atol=1e-4)
    names = sorted(p.name for p in five_views.iterdir())
    assert {frozenset(p) for p in read_matches(db)} <= {frozenset(p) for p in zip(names, names[1:])}

    # a re-run reuses the cache: SEM does not run again (it replaces the features, with a backup)
    raw_stamp = (cache / "matches_raw.h5").stat().st_mtime_ns
    before = {n: k.copy() for n, k in kps.items()}
    caplog.set_level(logging.INFO, logger="sem_sfm")
    assert main(argv + ["--replace-features"]) == 0
    assert "match: all 4 pairs already in" in caplog.text
    assert (cache / "matches_raw.h5").stat().st_mtime_ns == raw_stamp
    assert len(list(tmp_path.glob("database.db.bak-*"))) == 1
    after = read_keypoints(db)
    assert sorted(after) == sorted(before) and all(np.array_equal(after[n], before[n]) for n in before)
    assert read_database_layout(db) == layout and non_feature_digest(db) == digest

    # without a database --output_path stays required
    line = _error(capsys, ["match", "--image_path", five_views, "--pairs_path", cache / "pairs.txt"])
    assert "required: --output_path" in line
