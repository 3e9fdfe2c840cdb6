"""pipelines/engine_parts.py (``bench_engines.py --engines``): SEM's parts exported to ONNX and run by ONNX Runtime /
OpenVINO give the eager matches. Skipped where those packages are absent (they are no dependencies of sem_sfm)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")  # torch.onnx's dynamo exporter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "pipelines"))

import engine_parts  # noqa: E402
import gpu_check  # noqa: E402

PARTS = ["encode", "matcher", "attention", "fine"]


def _engines() -> list[str]:
    out = []
    for name in ("onnxruntime", "openvino"):
        try:
            __import__(name)
            out.append(name)
        except ImportError:
            pass
    return out


@pytest.mark.skipif(not _engines(), reason="neither onnxruntime nor openvino installed")
def test_engine_parts_give_the_eager_matches():
    """Run in a child process: with ONNX Runtime's and OpenVINO's native libraries loaded into pytest's own
    process, a later test (test_interrupt's Ctrl-C of sem_sfm.model.epipolar.for_blocks' threads) crashed the
    whole run with a segmentation fault."""
    import subprocess

    code = f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_engines; test_engines._check()"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, (r.stdout[-4000:], r.stderr[-4000:])


def _check():
    from sem_sfm.match import MatchConfig, load_model

    torch.set_num_threads(1)
    floor = MatchConfig().min_confidence
    model = load_model(MatchConfig(), "cpu")  # the shipped weights: they use the band on the demo pairs
    a, b = gpu_check.demo_pairs(1)[0]
    imgs = {n: gpu_check.demo_image(n, 384) for n in (a, b)}  # 384x288: no padding (multiples of 32)
    with torch.inference_mode():
        encs = {n: model.encode(im) for n, im in imgs.items()}
        ref = model.match_encoded(encs[a], encs[b], {"min_confidence": floor})
    assert ref["fallbacks"]["ok"] == model.conf.num_iterations  # every iteration ran the band graphs
    assert ref["matches_coarse"].shape[0] > 100
    kinds = [k for k in engine_parts.engine_kinds(_engines()) if k[2] != "bf16"]  # bf16 is not expected to agree
    eng = engine_parts.EngineParts(model, [k[1] for k in kinds], floor)
    eng.kinds = kinds
    variants = eng.variants(PARTS, imgs)
    assert len(variants) == len(PARTS) * len(kinds)
    for name, (m, own) in variants.items():
        e = own or encs
        with torch.inference_mode():
            out = m.match_encoded(e[a], e[b], {"min_confidence": floor})
        c = gpu_check.compare(ref, out)
        # bench_engines' tolerance (gpu_check's CUDA-vs-CPU one): float rounding may move a confident match of M_0
        # and with it the RANSAC F of the next iteration, hence not exact equality
        assert c["shared"] >= 0.98 and 0.98 <= c["count_ratio"] <= 1.02, (name, c)
        assert c["median_px"] < 0.05, (name, c)
    # each part's graph really ran (the plugged functions fall back to eager only for shapes they do not cover)
    exported = {k[0] for k in eng.paths}
    assert exported == {"encode", "matcher_dense", "matcher_band", "attention", "fine"}
