"""Pairs: exhaustive / sequential / loop-closure contents, pairs-file validation, the stage and its CLI."""

from __future__ import annotations

import json
from itertools import combinations

import cv2
import numpy as np
import pytest

from sem_sfm import pairs as P
from sem_sfm.cli import main as cli_main
from sem_sfm.errors import SemSfmError


def names(n):
    return [f"img_{i:03d}.jpg" for i in range(n)]


def as_set(pairs):
    return {frozenset(p) for p in pairs}


@pytest.mark.parametrize("n", [0, 1, 2, 7])
def test_exhaustive_is_all_unordered_pairs(n):
    ps = P.pairs_exhaustive(names(n))
    assert len(ps) == n * (n - 1) // 2
    assert as_set(ps) == {frozenset(c) for c in combinations(names(n), 2)}
    assert all(a != b for a, b in ps)
    assert ps == P.pairs_exhaustive(names(n))  # deterministic


@pytest.mark.parametrize("n,overlap", [(10, 3), (5, 10), (2, 1), (30, 10)])
def test_sequential_counts_and_contents(n, overlap):
    ns = names(n)
    ps = P.pairs_sequential(ns, overlap=overlap)
    expected = {frozenset((ns[i], ns[j])) for i in range(n) for j in range(i + 1, n) if j - i <= overlap}
    assert as_set(ps) == expected
    assert len(ps) == len(expected)  # no repeats
    if n > overlap:
        assert len(ps) == overlap * n - overlap * (overlap + 1) // 2


def test_sequential_loop_closure_pairs_keyframes():
    ns = names(40)
    base = as_set(P.pairs_sequential(ns, overlap=3))
    ps = P.pairs_sequential(ns, overlap=3, loop_closure_every=10)
    assert len(ps) == len(as_set(ps))
    extra = as_set(ps) - base
    keys = [ns[i] for i in (0, 10, 20, 30)]
    assert extra == {frozenset(c) for c in combinations(keys, 2)}
    assert frozenset((ns[0], ns[30])) in as_set(ps)  # closes the loop back to the start
    # keyframes closer than `overlap` are already sequential pairs and are not repeated
    ps2 = P.pairs_sequential(ns[:10], overlap=3, loop_closure_every=2)
    assert len(ps2) == len(as_set(ps2))
    assert frozenset((ns[0], ns[8])) in as_set(ps2)


def test_sequential_rejects_bad_arguments():
    with pytest.raises(ValueError):
        P.pairs_sequential(names(4), overlap=0)
    with pytest.raises(ValueError):
        P.pairs_sequential(["a", "a"], overlap=1)


def test_write_read_round_trip_dedups_and_handles_spaces(tmp_path):
    ns = ["a.jpg", "sub/b.jpg", "with space.jpg", "d e f.png"]
    ps = [("a.jpg", "sub/b.jpg"), ("sub/b.jpg", "a.jpg"), ("with space.jpg", "d e f.png"), ("a.jpg", "d e f.png")]
    path = P.write_pairs(tmp_path / "p.txt", ps)
    assert path.read_text().splitlines() == ["a.jpg sub/b.jpg", "with space.jpg d e f.png", "a.jpg d e f.png"]
    assert P.read_pairs(path, ns) == [ps[0], ps[2], ps[3]]
    # without the name list, only two-token lines can be parsed
    (tmp_path / "q.txt").write_text("# comment\n\na.jpg sub/b.jpg\n  sub/b.jpg   c.jpg  \nc.jpg a.jpg\n")
    assert P.read_pairs(tmp_path / "q.txt") == [("a.jpg", "sub/b.jpg"), ("sub/b.jpg", "c.jpg"), ("c.jpg", "a.jpg")]


@pytest.mark.parametrize(
    "text,lineno,what",
    [
        ("a.jpg b.jpg\nc.jpg\n", 2, "expected two image names"),
        ("a.jpg b.jpg\n\nx y z\n", 3, "expected two image names"),
        ("a.jpg a.jpg\n", 1, "with itself"),
        ("a.jpg b.jpg\nb.jpg zzz.jpg\n", 2, "'zzz.jpg' is not among"),
    ],
)
def test_read_pairs_errors_name_file_and_line(tmp_path, text, lineno, what):
    path = tmp_path / "bad_pairs.txt"
    path.write_text(text)
    with pytest.raises(SemSfmError) as e:
        P.read_pairs(path, ["a.jpg", "b.jpg", "c.jpg"])
    msg = str(e.value)
    assert f"bad_pairs.txt:{lineno}:" in msg and what in msg


def test_read_pairs_missing_file(tmp_path):
    with pytest.raises(SemSfmError, match="does not exist"):
        P.read_pairs(tmp_path / "nope.txt")


def make_images(folder, rel_names, size=(48, 32)):
    rng = np.random.default_rng(0)
    for n in rel_names:
        p = folder / n
        p.parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(p), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def test_stage_writes_pairs_and_config_and_caches(tmp_path):
    img = tmp_path / "images"
    make_images(img, [f"seq/{i:02d}.png" for i in range(12)])
    out = tmp_path / "out" / "pairs.txt"
    conf = P.PairsConfig(mode="sequential", overlap=2, loop_closure_every=5)
    P.main(conf, img, out)
    got = P.read_pairs(out)
    ns = [f"seq/{i:02d}.png" for i in range(12)]
    assert got == P.pairs_sequential(ns, 2, 5)
    rec = json.loads(P.config_path_for(out).read_text())
    assert rec["config"] == {"mode": "sequential", "overlap": 2, "loop_closure_every": 5, "num_neighbours": 10,
                             "num_covisible": 20}
    assert rec["num_pairs"] == len(got) and rec["num_images"] == 12
    # same config: reused; different config: refused without overwrite, replaced with it
    mtime = out.stat().st_mtime_ns
    P.main(conf, img, out)
    assert out.stat().st_mtime_ns == mtime
    with pytest.raises(SemSfmError, match="overwrite"):
        P.main(P.PairsConfig(), img, out)
    P.main(P.PairsConfig(), img, out, overwrite=True)
    assert len(P.read_pairs(out)) == 66


def test_registered_mode_is_used(tmp_path):
    img = tmp_path / "images"
    make_images(img, ["a.png", "b.png", "c.png"])

    def star(image_names, conf, image_path, pairs_path):
        return [(image_names[0], n) for n in image_names[1:]]

    P.register_pairs_mode("test-star", star, replace=True)
    assert "test-star" in P.pairs_modes()
    out = P.main(P.PairsConfig(mode="test-star"), img, tmp_path / "p.txt")
    assert P.read_pairs(out) == [("a.png", "b.png"), ("a.png", "c.png")]
    with pytest.raises(ValueError):
        P.register_pairs_mode("test-star", star)
    with pytest.raises(SemSfmError, match="unknown pairs mode"):
        P.main(P.PairsConfig(mode="nope"), img, tmp_path / "q.txt")


def run_cli(capsys, argv):
    rc = cli_main(argv)
    err = capsys.readouterr().err
    return rc, err


def test_cli_pairs_modes_and_errors(tmp_path, capsys):
    img = tmp_path / "images"
    make_images(img, ["a.png", "b.png", "c.png", "d.png"])
    out = tmp_path / "pairs.txt"
    rc, err = run_cli(capsys, ["pairs", "--image_path", str(img), "--output_path", str(out)])
    assert rc == 0, err
    assert len(P.read_pairs(out)) == 6
    # existing output without --overwrite: refused, untouched
    before = out.read_bytes()
    rc, err = run_cli(capsys, ["pairs", "--image_path", str(img), "--output_path", str(out), "--mode", "sequential"])
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "overwrite" in err
    assert out.read_bytes() == before
    rc, err = run_cli(
        capsys,
        ["pairs", "--image_path", str(img), "--output_path", str(out), "--mode", "sequential", "--overlap", "1",
         "--overwrite"],
    )
    assert rc == 0, err
    assert P.read_pairs(out) == [("a.png", "b.png"), ("b.png", "c.png"), ("c.png", "d.png")]
    # from a file: unknown image -> one-line error naming file and line
    src = tmp_path / "in.txt"
    src.write_text("a.png d.png\nb.png ghost.png\n")
    rc, err = run_cli(capsys, ["pairs", "--image_path", str(img), "--output_path", str(tmp_path / "o.txt"),
                               "--pairs_path", str(src)])
    assert rc != 0 and len(err.strip().splitlines()) == 1
    assert "in.txt:2" in err and "ghost.png" in err
    assert not (tmp_path / "o.txt").exists()
    src.write_text("a.png d.png\nd.png a.png\n")
    rc, err = run_cli(capsys, ["pairs", "--image_path", str(img), "--output_path", str(tmp_path / "o.txt"),
                               "--pairs_path", str(src)])
    assert rc == 0, err
    assert P.read_pairs(tmp_path / "o.txt") == [("a.png", "d.png")]


def test_cli_pairs_bad_folders(tmp_path, capsys):
    rc, err = run_cli(capsys, ["pairs", "--image_path", str(tmp_path / "missing"), "--output_path",
                               str(tmp_path / "p.txt")])
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "does not exist" in err
    (tmp_path / "empty").mkdir()
    rc, err = run_cli(capsys, ["pairs", "--image_path", str(tmp_path / "empty"), "--output_path",
                               str(tmp_path / "p.txt")])
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "no image" in err
