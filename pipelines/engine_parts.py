"""ONNX Runtime and OpenVINO for the parts of SEM's forward pass, for ``pipelines/bench_engines.py --engines``.

Each part is a small ``nn.Module`` with the part's inputs as plain tensors (fixed shapes, the demo's 640x480; the
fine stage's match count K is a dynamic axis), exported with ``torch.onnx.export`` (dynamo exporter, the legacy
TorchScript exporter where that fails) into a temporary folder, loaded by the engine, and either timed alone on
inputs captured from an eager run (:meth:`EngineParts.time_parts`) or plugged into a copy of the model in place of
the eager part (:meth:`EngineParts.variants`: the copy's ``match_encoded`` then runs the other parts eagerly).

Parts (shapes for one 640x480 pair: L = S = 4800 coarse cells, C = 96, Cg = 128, Cf = 32, H = 4 heads):

* ``encode``: image ``(1, 1, H, W)`` -> ``g (1, Lg, Cg)``, ``c (1, L, C)``, ``f2 (1, Cf, H/2, W/2)``;
* ``matcher``: dense (M_0) ``c0 (1, L, C)``, ``c1 (1, S, C)`` -> ``row_max (1, L)``, ``row_arg (1, L)`` long,
  ``col_max (1, S)``, ``lse_row (1, L)``, ``lse_col (1, S)``; banded: also ``lines (1, L, 3)``, ``keys (1, S, 3)``
  and ``half_width ()`` (the filled band of :class:`~sem_sfm.model.epipolar.EpipolarBand`: key j allowed for
  query i when ``|lines_i . keys_j| <= half_width``, every key for a row with none);
* ``attention``: one :class:`~sem_sfm.model.epipolar.EpipolarAttention` layer, ``x (1, L, C)``, ``source (1, S,
  C)``, lines, keys, half_width -> ``(1, L, C)``, the band as a dense boolean mask of SDPA;
* ``fine``: :class:`~sem_sfm.model.fine.FineRefinement`, maps, coarse tokens and ``b, i, j (K,)`` -> offsets
  ``(K, 2)``, std ``(K,)``.

Engines: ``onnxruntime`` (CPUExecutionProvider, all graph optimisations, ``threads`` intra-op threads, one
inter-op thread) and ``openvino`` (CPU, ``INFERENCE_PRECISION_HINT`` f32, and bf16 where the CPU lists BF16 in
``OPTIMIZATION_CAPABILITIES``; latency hint, one stream, ``threads`` inference threads).
"""

from __future__ import annotations

import atexit
import contextlib
import copy
import dataclasses
import io
import logging
import shutil
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as Fnn
from torch import nn

from sem_sfm.model.epipolar import NEG, BandMatchResult, EpipolarBand
from sem_sfm.model.fine import gather_windows, spatial_expectation
from sem_sfm.model.sem import SEM, fast_band_match

# the exporter's notes on torchvision ops it cannot register (not used here)
logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)

# ----------------------------------------------------------------------------- exportable parts


class EncodeGraph(nn.Module):
    """``SEM.encode`` of one image of a fixed size: ``(1, 1, H, W)`` -> (g, c, f2)."""

    def __init__(self, model: SEM):
        super().__init__()
        self.m = model

    def forward(self, image):
        m = self.m
        g, c, f2 = m.backbone(m._pad(image))
        e = m._encode_tokens(tuple(image.shape[-2:]), g, c, f2)
        return e["g"], e["c"], e["f2"]


def _dual_softmax_outputs(x, keep=None):
    """Similarities ``x (1, L, S)`` (masked entries already NEG) -> row max/argmax, column max, log-sum-exps."""
    lr = torch.logsumexp(x, -1, keepdim=True)  # (1, L, 1)
    lc = torch.logsumexp(x, -2, keepdim=True)  # (1, 1, S)
    lg = 2 * x - lr - lc
    if keep is not None:
        lg = torch.where(keep, lg, torch.tensor(NEG, dtype=x.dtype))
    rm, ra = lg.max(-1)
    return rm, ra, lg.amax(-2), lr[..., 0], lc[:, 0]


class DenseMatchGraph(nn.Module):
    """The dense dual softmax of M_0 (no padding): c0, c1 -> row_max, row_arg, col_max, lse_row, lse_col."""

    def __init__(self, temperature: float):
        super().__init__()
        self.t = float(temperature)

    def forward(self, c0, c1):
        x = torch.bmm(c0, c1.transpose(1, 2)) * (1.0 / (c0.shape[-1] * self.t))
        return _dual_softmax_outputs(x)


def _band_keep(lines, keys, half_width):
    """``(1, L, S)`` bool filled band: ``|lines . keys| <= half_width``; a row with no key gets every key."""
    keep = torch.bmm(lines, keys.transpose(1, 2)).abs() <= half_width
    return keep | ~keep.any(-1, keepdim=True)


class BandMatchGraph(nn.Module):
    """The banded dual softmax: c0, c1, lines, keys, half_width -> as :class:`DenseMatchGraph`."""

    def __init__(self, temperature: float):
        super().__init__()
        self.t = float(temperature)

    def forward(self, c0, c1, lines, keys, half_width):
        keep = _band_keep(lines, keys, half_width)
        x = torch.bmm(c0, c1.transpose(1, 2)) * (1.0 / (c0.shape[-1] * self.t))
        x = torch.where(keep, x, torch.tensor(NEG, dtype=x.dtype))
        return _dual_softmax_outputs(x, keep)


class AttentionGraph(nn.Module):
    """One epipolar cross-attention layer with the band as a dense mask: x, source, lines, keys, half_width."""

    def __init__(self, layer):
        super().__init__()
        self.ep = layer

    def forward(self, x, source, lines, keys, half_width):
        ep = self.ep
        B, L, C = x.shape
        S = source.shape[1]
        q = ep.q_proj(x).view(B, L, ep.nhead, ep.dim).transpose(1, 2)
        k = ep.k_proj(source).view(B, S, ep.nhead, ep.dim).transpose(1, 2)
        v = ep.v_proj(source).view(B, S, ep.nhead, ep.dim).transpose(1, 2)
        keep = _band_keep(lines, keys, half_width)[:, None]  # (1, 1, L, S)
        msg = Fnn.scaled_dot_product_attention(q, k, v, attn_mask=keep).transpose(1, 2).reshape(B, L, C)
        msg = ep.norm1(ep.merge(msg))
        msg = ep.norm2(ep.mlp(torch.cat([x, msg], dim=-1)))
        return x + msg


class FineGraph(nn.Module):
    """The fine refinement: f2_0, f2_1, c0, c1, b, i, j -> offsets, std (K dynamic)."""

    def __init__(self, fine):
        super().__init__()
        self.f = fine

    def forward(self, f2_0, f2_1, c0, c1, b, i, j):
        # FineRefinement.forward's inference path, with slices for its ``split(k)`` (whose chunk count would
        # make torch.export specialise K)
        f, w = self.f, self.f.window
        k = b.shape[0]
        win0 = gather_windows(f2_0, w, b, i)
        win1 = gather_windows(f2_1, w, b, j)
        if f.concat_coarse:
            cc0 = f.down_proj(c0[b, i])
            cc1 = f.down_proj(c1[b, j])
            win0 = f.merge_feat(torch.cat([win0, cc0[:, None].expand_as(win0)], dim=-1))
            win1 = f.merge_feat(torch.cat([win1, cc1[:, None].expand_as(win1)], dim=-1))
        win0, win1 = f.block(win0, win1)
        centre = win0[:, (w * w) // 2]
        sim = torch.einsum("kc,knc->kn", centre, win1) / centre.shape[-1] ** 0.5
        return spatial_expectation(torch.softmax(sim, dim=1).view(k, w, w))


# ----------------------------------------------------------------------------- engines


def _ov_core():
    import openvino as ov

    return ov.Core()


class OrtRunner:
    """An ONNX Runtime session: ``runner(*tensors)`` -> list of numpy outputs."""

    def __init__(self, path: Path, threads: int):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.names = [i.name for i in self.sess.get_inputs()]

    def __call__(self, *arrays):
        return self.sess.run(None, dict(zip(self.names, arrays)))


class OvRunner:
    """An OpenVINO compiled model (CPU): ``runner(*tensors)`` -> list of numpy outputs (copied)."""

    def __init__(self, path: Path, threads: int, precision: str):
        core = _ov_core()
        self.cm = core.compile_model(str(path), "CPU", {
            "INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": precision})
        self.rq = self.cm.create_infer_request()
        self.n_in = len(self.cm.inputs)

    def __call__(self, *arrays):
        r = self.rq.infer(list(arrays[: self.n_in]))
        return [np.array(r[o], copy=True) for o in self.cm.outputs]


def engine_kinds(engines: list[str]) -> list[tuple[str, str, str | None]]:
    """(label, engine, OpenVINO precision) of each engine setting to measure."""
    out = []
    for e in engines:
        if e == "onnxruntime":
            out.append(("onnxruntime", e, None))
        elif e == "openvino":
            out.append(("openvino f32", e, "f32"))
            if "BF16" in _ov_core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
                out.append(("openvino bf16", e, "bf16"))
    return out


def _np(t):
    return t.detach().contiguous().numpy() if torch.is_tensor(t) else np.asarray(t)


# ----------------------------------------------------------------------------- the parts on engines


class EngineParts:
    """Exports of ``model``'s parts (cached by part, weights and shapes) and engine runners for them."""

    def __init__(self, model: SEM, engines: list[str], floor: float):
        self.model = model
        self.kinds = engine_kinds(engines)
        self.floor = floor
        self.dir = Path(tempfile.mkdtemp(prefix="sem_onnx_"))  # the exported graphs, removed at exit
        atexit.register(shutil.rmtree, self.dir, True)
        self.paths: dict = {}
        self.runners: dict = {}
        self.exporter: dict = {}

    # -- export
    def _export(self, key: tuple, module: nn.Module, args: tuple, names: list[str], outs: list[str],
                dynamic: dict | None = None) -> Path:
        if key in self.paths:
            return self.paths[key]
        path = self.dir / f"{len(self.paths)}_{key[0]}.onnx"
        t0 = time.perf_counter()
        log, note = io.StringIO(), ""
        with torch.no_grad(), warnings.catch_warnings(), contextlib.redirect_stdout(log), \
                contextlib.redirect_stderr(log):
            warnings.simplefilter("ignore")
            try:
                torch.onnx.export(module, args, str(path), input_names=names, output_names=outs, dynamo=True,
                                  dynamic_shapes=dynamic, opset_version=18, verbose=False)
                how = "dynamo"
            except Exception as ex:  # noqa: BLE001 - report and fall back to the TorchScript exporter
                lines = [ln.strip() for ln in str(ex).splitlines() if ln.strip()]
                cause = next((ln for ln in lines if "data-dependent" in ln or "Error" in ln[:40]), lines[-1] if lines
                             else "")
                note = f"; dynamo exporter failed: {type(ex).__name__}: {cause[:160]}"
                dyn_axes = None if dynamic is None else {n: {0: "K"} for n, d in dynamic.items() if d}
                torch.onnx.export(module, args, str(path), input_names=names, output_names=outs, dynamo=False,
                                  dynamic_axes=dyn_axes, opset_version=17)
                how = "legacy TorchScript"
        self.exporter[key[0]] = how
        mb = path.stat().st_size / 1e6
        print(f"  exported {key[0]} ({how}, {time.perf_counter() - t0:.1f} s, {mb:.2f} MB{note})", flush=True)
        self.paths[key] = path
        return path

    def runner(self, kind: tuple, key: tuple, module, args, names, outs, dynamic=None, threads: int = 1):
        rk = (kind[0], threads, key)
        if rk not in self.runners:
            path = self._export(key, module, args, names, outs, dynamic)
            self.runners[rk] = (OrtRunner(path, threads) if kind[1] == "onnxruntime"
                                else OvRunner(path, threads, kind[2]))
        return self.runners[rk]

    # -- the part graphs, by the eager call's arguments
    def encode_fn(self, model: SEM, kind, threads=1):
        def enc(image):
            key = ("encode", tuple(image.shape))  # copies of one model: same weights
            r = self.runner(kind, key, EncodeGraph(model).eval(), (image,), ["image"], ["g", "c", "f2"],
                            threads=threads)
            g, c, f2 = (torch.from_numpy(o) for o in r(_np(image)))
            return {"g": g, "c": c, "f2": f2, "hw": tuple(image.shape[-2:])}

        return enc

    @staticmethod
    def _plain_band(mask) -> bool:
        return (isinstance(mask, EpipolarBand) and mask.key_valid is None and mask.lines.shape[0] == 1
                and (mask.dense_pairs is None or not bool(mask.dense_pairs.any())))

    def match_fn(self, model: SEM, kind, threads=1):
        """A replacement of ``SEM._match`` (B = 1, no padding; anything else: eager)."""

        def match(c0, c1, mask, gt_idx, stats=None, workers=1):
            if gt_idx is not None or c0.shape[0] != 1 or not (mask is None or self._plain_band(mask)):
                return SEM._match(model, c0, c1, mask, gt_idx, stats, workers)
            t = model.conf.temperature
            if mask is None:
                key = ("matcher_dense", tuple(c0.shape), tuple(c1.shape))
                r = self.runner(kind, key, DenseMatchGraph(t), (c0, c1), ["c0", "c1"],
                                ["row_max", "row_arg", "col_max", "lse_row", "lse_col"], threads=threads)
                outs = r(_np(c0), _np(c1))
            else:
                hw = torch.tensor(float(mask.half_width))
                a = (c0, c1, mask.lines.float().contiguous(), mask.keys.float().contiguous(), hw)
                key = ("matcher_band", tuple(c0.shape), tuple(c1.shape))
                r = self.runner(kind, key, BandMatchGraph(t), a, ["c0", "c1", "lines", "keys", "half_width"],
                                ["row_max", "row_arg", "col_max", "lse_row", "lse_col"], threads=threads)
                outs = r(*(_np(x) for x in a))
            rm, ra, cm, lr, lc = (torch.from_numpy(o) for o in outs)
            return BandMatchResult(rm, ra.long(), cm, torch.full_like(ra.long(), -1), lr, lc, None)

        return match

    def attention_fn(self, layer, kind, threads=1, tag: str = "it0"):
        """A replacement of ``EpipolarAttention.forward`` (plain bands; None / dense masks: eager)."""

        def attend(x, source, mask=None):
            if not self._plain_band(mask) or x.shape[0] != 1:
                return type(layer).forward(layer, x, source, mask)
            hw = torch.tensor(float(mask.half_width))
            a = (x, source, mask.lines.float().contiguous(), mask.keys.float().contiguous(), hw)
            key = ("attention", tag, tuple(x.shape), tuple(source.shape))
            r = self.runner(kind, key, AttentionGraph(layer).eval(), a,
                            ["x", "source", "lines", "keys", "half_width"], ["out"], threads=threads)
            return torch.from_numpy(r(*(_np(v) for v in a))[0])

        return attend

    def fine_fn(self, fine, kind, threads=1):
        """A replacement of ``FineRefinement.forward`` (K = 0: eager)."""

        def refine(f2_0, f2_1, c0, c1, b, i, j):
            if b.numel() == 0:
                return type(fine).forward(fine, f2_0, f2_1, c0, c1, b, i, j)
            a = (f2_0, f2_1, c0, c1, b, i, j)
            names = ["f2_0", "f2_1", "c0", "c1", "b", "i", "j"]
            kd = torch.export.Dim("K", min=2, max=1 << 20)
            dyn = {n: ({0: kd} if n in ("b", "i", "j") else None) for n in names}
            key = ("fine", tuple(f2_0.shape), tuple(f2_1.shape), tuple(c0.shape))
            r = self.runner(kind, key, FineGraph(fine).eval(), a, names, ["offsets", "std"], dyn, threads=threads)
            off, std = r(*(_np(v) for v in a))
            return torch.from_numpy(off), torch.from_numpy(std)

        return refine

    # -- table 2: the model with one part on one engine
    def variants(self, parts: list[str], imgs: dict) -> dict:
        """name -> (model copy with ``part`` on the engine, its own encodings or None), every (part, engine)."""
        out = {}
        for kind in self.kinds:
            for part in parts:
                m = copy.deepcopy(self.model)
                own = None
                if part == "encode":
                    enc = self.encode_fn(m, kind)
                    own = {n: enc(im) for n, im in imgs.items()}
                elif part == "matcher":
                    m._match = self.match_fn(m, kind)
                elif part == "attention":
                    for t, blk in enumerate(m.iterations):
                        blk.epipolar.forward = self.attention_fn(blk.epipolar, kind, tag=f"it{t}")
                elif part == "fine":
                    m.fine.forward = self.fine_fn(m.fine, kind)
                else:
                    raise ValueError(f"unknown part {part!r} (encode, matcher, attention, fine)")
                out[f"{kind[0]}: {part}"] = (m, own)
        return out

    # -- table 1: each part alone
    def _capture(self, encs: dict, pair) -> dict:
        """The arguments of the first eager call of each part in ``match_encoded`` of ``pair``."""
        m = copy.deepcopy(self.model)
        got: dict = {}
        orig_match = m._match

        def match(c0, c1, mask, gt_idx, stats=None, workers=1):
            got.setdefault("matcher_dense" if mask is None else "matcher_band", (c0, c1, mask))
            return orig_match(c0, c1, mask, gt_idx, stats, workers)

        m._match = match
        layer = m.iterations[0].epipolar if len(m.iterations) else None
        if layer is not None:
            def attend(x, source, mask=None, layer=layer):
                got.setdefault("attention", (x, source, mask))
                return type(layer).forward(layer, x, source, mask)

            layer.forward = attend
        fine = m.fine

        def refine(*a):
            got.setdefault("fine", a)
            return type(fine).forward(fine, *a)

        fine.forward = refine
        with torch.inference_mode():
            m.match_encoded(encs[pair[0]], encs[pair[1]], {"min_confidence": self.floor})
        got["layer"] = None if layer is None else self.model.iterations[0].epipolar
        return got

    def time_parts(self, parts: list[str], imgs: dict, encs: dict, pair, repeats: int) -> dict:
        """Table 1: each part alone on the inputs of ``pair``, eager against each engine, 1 and 2 threads."""
        got = self._capture(encs, pair)
        model = self.model
        fresh = (lambda band: dataclasses.replace(band) if isinstance(band, EpipolarBand) else band)

        def eager_calls(threads: int) -> dict:
            calls = {}
            if "encode" in parts:
                calls["encode"] = lambda: model.encode(imgs[pair[0]])  # one intra-op thread, as in sem-sfm match
            if "matcher" in parts:
                for k in ("matcher_dense", "matcher_band"):
                    if k in got:
                        c0, c1, mask = got[k]
                        calls[k] = (lambda c0=c0, c1=c1, mask=mask: fast_band_match(
                            c0, c1, mask, model.conf.temperature, workers=threads))
            if "attention" in parts and "attention" in got and self._plain_band(got["attention"][2]):
                x, src, band = got["attention"]

                def att(x=x, src=src, band=band):  # a band as the real path has it: its block plan not yet built
                    b = fresh(band)
                    b.workers = threads
                    return got["layer"](x, src, b)

                calls["attention"] = att
            if "fine" in parts and "fine" in got:
                a = got["fine"]
                calls["fine"] = lambda a=a: model.fine(*a)
            return calls

        def engine_calls(kind, threads: int) -> dict:
            calls = {}
            if "encode" in parts:
                enc = self.encode_fn(model, kind, threads)
                calls["encode"] = lambda: enc(imgs[pair[0]])
            if "matcher" in parts:
                mf = self.match_fn(model, kind, threads)
                for k in ("matcher_dense", "matcher_band"):
                    if k in got:
                        c0, c1, mask = got[k]
                        calls[k] = (lambda c0=c0, c1=c1, mask=mask: mf(c0, c1, mask, None))
            if "attention" in parts and "attention" in got and self._plain_band(got["attention"][2]):
                x, src, band = got["attention"]
                af = self.attention_fn(got["layer"], kind, threads)
                calls["attention"] = lambda: af(x, src, band)
            if "fine" in parts and "fine" in got:
                ff = self.fine_fn(model.fine, kind, threads)
                calls["fine"] = lambda: ff(*got["fine"])
            return calls

        def timed(fn):
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            return time.process_time() - c0, time.perf_counter() - t0

        def diff(ref, out) -> str:
            """Largest difference of the float outputs; share of differing indexes (argmax) where any."""
            if isinstance(ref, dict):
                ref, out = [ref[k] for k in ("g", "c", "f2")], [out[k] for k in ("g", "c", "f2")]
            elif isinstance(ref, BandMatchResult):
                ref, out = [ref.row_max, ref.row_argmax, ref.col_max], [out.row_max, out.row_argmax, out.col_max]
            elif torch.is_tensor(ref):
                ref, out = [ref], [out]
            fl = max(float((a.float() - b.float()).abs().max()) for a, b in zip(ref, out) if a.is_floating_point())
            ints = [float((a != b).float().mean()) for a, b in zip(ref, out) if not a.is_floating_point()]
            return f"{fl:.2g}" + (f", argmax differs {100 * max(ints):.2f} %" if ints else "")

        print(f"\n# table 1: each part alone on demo pair {pair[0]}-{pair[1]}; median of {repeats} rounds, each round "
              "calling eager then every engine (interleaved); CPU = process CPU seconds (all threads), wall; x eager = "
              "eager's seconds / the engine's at the same thread count (CPU seconds at 1 thread, wall at 2)")
        print(f"{'part':<15}{'engine':<16}{'thr':>4}{'CPU s':>8}{'wall s':>8}{'x eager':>9}  max |diff| to eager")
        summary: dict = {}
        prev = torch.get_num_threads()
        for threads in (1, 2):
            torch.set_num_threads(threads)
            try:
                eager = eager_calls(threads)
                rows = {part: [("torch eager", fn)] for part, fn in eager.items()}
                for kind in self.kinds:
                    for part, fn in engine_calls(kind, threads).items():
                        rows[part].append((kind[0], fn))
                for part, entries in rows.items():
                    outs, times, ok = {}, {}, []
                    with torch.inference_mode():
                        for label, fn in entries:  # warm-up (export, compilation), the outputs compared
                            try:
                                outs[label] = fn()
                                ok.append((label, fn))
                            except Exception as ex:  # noqa: BLE001 - an engine that cannot run a part is a result
                                msg = f"{type(ex).__name__}: {str(ex)[:200]}"
                                print(f"{part:<15}{label:<16}{threads:>4}  FAILED: {msg}")
                                summary[f"{part} {label} {threads}t"] = {"failed": f"{type(ex).__name__}: {ex}"[:500]}
                        for _ in range(repeats):
                            for label, fn in ok:
                                times.setdefault(label, []).append(timed(fn))
                    ref = times["torch eager"]
                    r_cpu = statistics.median(t[0] for t in ref)
                    r_wall = statistics.median(t[1] for t in ref)
                    for label, _ in ok:
                        cpu = statistics.median(t[0] for t in times[label])
                        wall = statistics.median(t[1] for t in times[label])
                        x = r_cpu / cpu if threads == 1 else r_wall / wall
                        d = "" if label == "torch eager" else diff(outs["torch eager"], outs[label])
                        summary[f"{part} {label} {threads}t"] = {"cpu": cpu, "wall": wall, "x_eager": x, "diff": d}
                        print(f"{part:<15}{label:<16}{threads:>4}{cpu:>8.3f}{wall:>8.3f}{x:>9.2f}  {d}", flush=True)
            finally:
                torch.set_num_threads(prev)
        summary["exporter"] = dict(self.exporter)
        return summary
