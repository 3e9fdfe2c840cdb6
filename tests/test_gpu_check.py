"""pipelines/gpu_check.py: its CPU-only parts (arguments, the comparison, a tiny pairs/s run); CUDA parts skipped
without a GPU."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "pipelines"))

import gpu_check  # noqa: E402


def _out(cells, kp1, conf):
    return {"matches_coarse": torch.tensor(cells, dtype=torch.long).reshape(-1, 3),
            "keypoints1": torch.tensor(kp1, dtype=torch.float32).reshape(-1, 2),
            "confidence": torch.tensor(conf, dtype=torch.float32)}


def test_parse_args():
    a = gpu_check.parse_args(["--out", "x"])
    assert a.device == "cuda" and a.size_list == [640, 832] and a.batch_list == [1, 2, 4, 8, 16]
    assert a.preset_list == ["shipped", "paper"] and a.reconstruct
    q = gpu_check.parse_args(["--out", "x", "--device", "cpu", "--quick", "--no-reconstruct"])
    assert (q.pairs, q.size_list, q.batch_list, q.repeats, q.reconstruct) == (2, [160], [1, 2], 1, False)
    for bad in (["--presets", "lofter"], ["--batches", "0"], ["--pairs", "0"]):
        with pytest.raises(SystemExit):
            gpu_check.parse_args(["--out", "x", *bad])
    with pytest.raises(SystemExit):
        gpu_check.parse_args([])  # --out is required


def test_compare_and_agrees():
    ref = _out([[0, 5, 7], [0, 9, 11], [0, 20, 3], [0, 30, 4]], [[10, 10], [20, 20], [30, 30], [40, 40]],
               [0.9, 0.8, 0.7, 0.6])
    same = gpu_check.compare(ref, ref)
    assert same["shared"] == 1.0 and same["max_px"] == 0.0 and same["count_ratio"] == 1.0
    # one match lost, one moved by 0.5 px, one confidence changed, and the order of the rest changed
    got = _out([[0, 20, 3], [0, 5, 7], [0, 9, 11]], [[30, 30], [10, 10.5], [20, 20]], [0.7, 0.9, 0.75])
    c = gpu_check.compare(ref, got)
    assert c["shared"] == 0.75 and c["count_ratio"] == 0.75
    assert c["max_px"] == pytest.approx(0.5) and c["median_px"] == 0.0
    assert c["max_conf_diff"] == pytest.approx(0.05)
    assert gpu_check.agrees([same], 1.0, 1e-5) and not gpu_check.agrees([same, c], 0.9, 0.05)
    assert gpu_check.agrees([c], 0.75, 0.05)
    # a match to another cell is not shared
    other = _out([[0, 5, 8]], [[10, 10]], [0.9])
    assert gpu_check.compare(_out([[0, 5, 7]], [[10, 10]], [0.9]), other)["shared"] == 0.0
    assert gpu_check.compare(_out([], [], []), _out([], [], []))["shared"] == 1.0


def test_cpu_only_run(tmp_path):
    """The whole script on the CPU at --quick sizes: CPU vs CPU agrees exactly, pairs/s measured, CUDA parts
    recorded as skipped."""
    assert gpu_check.main(["--out", str(tmp_path), "--device", "cpu", "--quick"]) == 0
    r = json.loads((tmp_path / "gpu_check.json").read_text())
    cc = r["cpu_vs_cpu"]
    assert cc["agrees"] and cc["shared_min"] == 1.0 and cc["max_px"] == 0.0 and cc["pairs"] == 2
    assert all(p["ref_matches"] > 0 for p in cc["per_pair"])  # a real comparison, not of empty outputs
    for key in ("shipped 160px fp32", "paper 160px fp32"):
        s = r["speed"][key]
        assert s["batch1"] > 0 and s["best"] >= s["batch1"] and s["best_batch"] in (1, 2)
    assert "skipped" in r["mixed_precision"] and "skipped" in r["reconstruct"]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_parts(tmp_path):
    assert gpu_check.main(["--out", str(tmp_path), "--quick", "--no-reconstruct"]) == 0
    r = json.loads((tmp_path / "gpu_check.json").read_text())
    assert r["cuda_vs_cpu"]["agrees"] and "shared_min" in r["mixed_precision"]
