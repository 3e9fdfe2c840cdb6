"""Safety of outputs: one run per output folder (a lock), the ``--overwrite`` policy, atomic files.

Lock
    :func:`output_lock` (a context manager) creates ``OUTPUT_PATH/.sem-sfm.lock`` while a stage
    works in ``OUTPUT_PATH``. The lock file is JSON ``{"pid", "host", "start_time", "command",
    "created"}`` and is created atomically (written to a temporary file, then hard-linked to its
    name, which fails if a lock exists), so it is never seen half-written. A second run on the
    same folder is refused with a :class:`~sem_sfm.errors.SemSfmError` that names the holder.
    A lock whose process is gone (same host, pid not alive, or alive but started at another
    time, i.e. a reused pid) is stale: it is taken over with a warning, so a run killed with
    ``kill -9`` never blocks the next one. A lock from another host cannot be checked and is
    honoured; the message says which file to delete if that run is known to be dead. The same
    process may nest locks on the same folder (re-entrant). The lock file is hidden and is not
    an output: the "folder is not empty" checks ignore it (:data:`LOCK_NAME`).

Overwrite policy (what every stage does; see ``docs/reliability.md``)
    A stage writes only into its own output; an existing output that the stage did not make,
    or made with other settings, is refused unless ``overwrite=True`` (``--overwrite``), which
    replaces only the files that stage owns. :func:`refuse_existing` is the one-line check for
    single-file outputs.

Atomic files
    :func:`atomic_write_bytes` (and :func:`sem_sfm.config.atomic_write_text`) write to a
    temporary file in the same folder, ``fsync`` and ``os.replace``: a reader sees the old file
    or the new one, never a half-written one. :func:`atomic_output` does the same for code that
    writes a file by path (``with atomic_output(p) as tmp: write(tmp)``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import sys
import time
from pathlib import Path
from typing import Iterator

from .errors import SemSfmError

logger = logging.getLogger(__name__)

LOCK_NAME = ".sem-sfm.lock"  # inside the output folder; ignored by "folder is not empty" checks

# (resolved folder) -> nesting depth, for re-entrant locks held by this process
_HELD: dict[str, int] = {}
# folders that acquire_lock created (removed again on release if still empty)
_CREATED: set[str] = set()


# ----------------------------------------------------------------------------- processes


def _process_start_time(pid: int) -> str | None:
    """Start time of ``pid`` in clock ticks since boot (Linux ``/proc``); None where unknown."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read().decode("ascii", "replace")
    except OSError:
        return None
    # field 2 (comm) is in parentheses and may hold spaces: split after the last ')'
    rest = data.rsplit(")", 1)[-1].split()
    return rest[19] if len(rest) > 19 else None  # field 22 overall


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host (a zombie counts as dead)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except (OSError, OverflowError):
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().decode("ascii", "replace").rsplit(")", 1)[-1].split()[0]
        if state == "Z":
            return False
    except (OSError, IndexError):
        pass
    return True


def _host() -> str:
    return socket.gethostname()


def _lock_payload() -> dict:
    pid = os.getpid()
    return {
        "pid": pid,
        "host": _host(),
        "start_time": _process_start_time(pid),
        "command": " ".join(sys.argv)[:500],
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def read_lock(path: str | os.PathLike) -> dict | None:
    """The holder recorded in a lock file, ``{}`` if unreadable, None if there is none."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError):
        return {}
    try:
        d = json.loads(text)
    except ValueError:
        return {}
    return d if isinstance(d, dict) else {}


def lock_is_stale(holder: dict) -> bool:
    """True when the holder of a lock is certainly dead (same host, process gone or pid reused)."""
    if not holder:
        return True  # unreadable: cannot be a live lock (locks are created complete)
    if holder.get("host") != _host():
        return False
    try:
        pid = int(holder.get("pid"))
    except (TypeError, ValueError):
        return True
    if not pid_alive(pid):
        return True
    recorded = holder.get("start_time")
    now = _process_start_time(pid)
    return recorded is not None and now is not None and str(recorded) != str(now)


def _describe(holder: dict) -> str:
    if not holder:
        return "an unknown process"
    return (f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('created')}"
            f" ({holder.get('command', '')!s})")


def _try_create(lock_path: Path, payload: dict) -> bool:
    """Create ``lock_path`` holding ``payload`` atomically; False if it already exists."""
    tmp = lock_path.with_name(f"{lock_path.name}.{os.getpid()}.{time.monotonic_ns()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(payload, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())
    try:
        os.link(tmp, lock_path)
        return True
    except FileExistsError:
        return False
    except OSError:
        # file systems without hard links: exclusive create, then write (tiny window of an empty file)
        try:
            fd = os.open(lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(json.dumps(payload, sort_keys=True) + "\n")
        return True
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def acquire_lock(output_path: str | os.PathLike, what: str = "sem-sfm") -> Path:
    """Take the lock of the folder ``output_path`` (created if missing); returns the lock file.

    Raises :class:`SemSfmError` if another live process holds it. Prefer :func:`output_lock`.
    """
    folder = Path(output_path)
    if folder.exists() and not folder.is_dir():
        raise SemSfmError(f"output path {folder} exists and is not a folder")
    key = str(folder.resolve())
    lock_path = folder / LOCK_NAME
    if _HELD.get(key):
        _HELD[key] += 1
        return lock_path
    if not folder.exists():
        folder.mkdir(parents=True, exist_ok=True)
        _CREATED.add(key)
    payload = _lock_payload()
    for _ in range(5):
        if _try_create(lock_path, payload):
            _HELD[key] = 1
            return lock_path
        holder = read_lock(lock_path)
        if holder is None:  # released meanwhile
            continue
        if holder.get("pid") == os.getpid() and holder.get("host") == payload["host"] \
                and str(holder.get("start_time")) == str(payload["start_time"]):
            _HELD[key] = 1  # our own lock (e.g. left by code that did not release it)
            return lock_path
        if not lock_is_stale(holder):
            _CREATED.discard(key)
            raise SemSfmError(
                f"output folder {folder} is in use by another {what} run ({_describe(holder)}); "
                f"wait for it to finish, or, if it is dead (e.g. on another machine), delete {lock_path}"
            )
        logger.warning("output folder %s: taking over the stale lock of %s (that process is gone)",
                       folder, _describe(holder))
        # Replace the stale lock only if it is still the one we judged stale.
        stale = lock_path.with_name(f"{lock_path.name}.stale.{os.getpid()}")
        try:
            os.replace(lock_path, stale)
        except FileNotFoundError:
            continue
        moved = read_lock(stale)
        if moved != holder:  # someone else's fresh lock: put it back and retry
            with contextlib.suppress(OSError):
                os.link(stale, lock_path)
        with contextlib.suppress(OSError):
            stale.unlink()
    raise SemSfmError(f"output folder {folder}: could not take the lock {lock_path} (contended); try again")


def release_lock(output_path: str | os.PathLike) -> None:
    """Release a lock taken by :func:`acquire_lock` in this process (outermost release removes it)."""
    folder = Path(output_path)
    key = str(folder.resolve())
    n = _HELD.get(key, 0)
    if n > 1:
        _HELD[key] = n - 1
        return
    _HELD.pop(key, None)
    lock_path = folder / LOCK_NAME
    holder = read_lock(lock_path)
    if holder and holder.get("pid") == os.getpid() and holder.get("host") == _host():
        with contextlib.suppress(OSError):
            lock_path.unlink()
    if key in _CREATED:  # a run that failed before writing anything leaves no empty folder
        _CREATED.discard(key)
        with contextlib.suppress(OSError):
            folder.rmdir()


@contextlib.contextmanager
def output_lock(output_path: str | os.PathLike, what: str = "sem-sfm") -> Iterator[Path]:
    """``with output_lock(out): ...`` holds the folder's lock for the block (see the module doc)."""
    lock = acquire_lock(output_path, what)
    try:
        yield lock
    finally:
        release_lock(output_path)


def is_lock_file(name: str) -> bool:
    """Whether a folder entry is sem-sfm's lock (or one of its temporary files)."""
    return name == LOCK_NAME or name.startswith(LOCK_NAME + ".")


# ----------------------------------------------------------------------------- overwrite policy


def refuse_existing(path: str | os.PathLike, what: str, overwrite: bool) -> None:
    """Raise :class:`SemSfmError` if ``path`` exists and ``overwrite`` is False."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise SemSfmError(f"{what} {path} already exists; pass --overwrite to replace it")


# ----------------------------------------------------------------------------- atomic files


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file, ``fsync`` and ``os.replace``."""
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            with contextlib.suppress(OSError):
                tmp.unlink()


# ----------------------------------------------------------------------------- Ctrl-C


@contextlib.contextmanager
def sigint_deferred(what: str | None = None, on_interrupt=None) -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) back while the block runs; afterwards deliver it to the handler that
    was in place (Python's default: :class:`KeyboardInterrupt` right after the block).

    For work that must not be cut in the middle:

    - short writes, e.g. the features written into a user's COLMAP database (pycolmap's
      transaction commits whatever was written when it is left by an exception);
    - waiting for worker threads (:func:`sem_sfm.model.epipolar.for_blocks`): a KeyboardInterrupt
      raised inside ``Thread.join()`` makes CPython 3.11 mark the thread as stopped although it
      still runs (bpo-45274's handling of an interrupted lock acquire releases the thread's
      tstate lock), so neither that join nor the interpreter's exit waits for it any more.

    ``what``: logged (warning) when Ctrl-C arrives. ``on_interrupt()``: called from the signal
    handler when it does (e.g. to tell workers to stop); it must not take locks. The block's own
    exception propagates unless Ctrl-C arrived too. Only in the main thread (the one Python
    delivers signals to); elsewhere the block runs unchanged.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def hold(signum, frame):  # noqa: ARG001 - signal handler signature
        if not received and what:
            logger.warning("interrupt received: finishing %s first", what)
        received.append(signum)
        if on_interrupt is not None:
            on_interrupt()

    previous = signal.signal(signal.SIGINT, hold)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
        if received:
            signal.raise_signal(signal.SIGINT)  # now handled as it would have been


# ----------------------------------------------------------------------------- out of memory


def is_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is an out-of-memory error of torch (CUDA or CPU allocator) or Python."""
    if isinstance(exc, MemoryError):
        return True
    try:
        import torch

        if isinstance(exc, torch.cuda.OutOfMemoryError):
            return True
    except Exception:  # pragma: no cover - torch missing
        pass
    msg = str(exc).lower()
    return isinstance(exc, RuntimeError) and ("out of memory" in msg or "can't allocate memory" in msg
                                              or "not enough memory" in msg)


class OomFallback:
    """Run a matcher forward pass, degrading instead of dying when memory runs out.

    ``guard = OomFallback(model, device)``; ``out = guard(image0 (B,1,H,W), image1 (B,1,H,W))``
    returns the model's output for the batch (``keypoints0 (K,2)``, ``keypoints1 (K,2)``,
    ``confidence (K,)``, ``batch_indexes (K,)``, ``fallbacks``). On out-of-memory it first splits
    the batch in halves (down to one pair), then, on a CUDA device, moves the model to the CPU for
    the rest of the run; each step is logged as a warning and recorded in :attr:`events`. The
    matches of a pair do not depend on the batch it was in, so the result is the same. Out of
    memory on the CPU with a single pair raises :class:`SemSfmError` (use a smaller resize_max).
    """

    def __init__(self, model, device: str):
        self.model = model
        self.device = device
        self.events: list[str] = []

    def __call__(self, image0, image1, use_amp: bool = False, extra: dict | None = None) -> dict:
        """``extra``: more inputs of the model's forward (``return_coarse_features``)."""
        import torch

        try:
            return self._forward(image0, image1, use_amp, extra)
        except Exception as e:  # noqa: BLE001 - filtered just below
            if not is_out_of_memory(e):
                raise
            err = e
        if self.device.startswith("cuda"):
            torch.cuda.empty_cache()
        b = int(image0.shape[0])
        if b > 1:
            h = b // 2
            self._event(f"out of memory on {self.device} with a batch of {b} pairs "
                        f"({tuple(image0.shape[-2:])} px): splitting it into {h} + {b - h}")
            first = self(image0[:h], image1[:h], use_amp, extra)
            second = self(image0[h:], image1[h:], use_amp, extra)
            return concat_outputs(first, second, h)
        if self.device.startswith("cuda"):
            self._event(f"out of memory on {self.device} with a single pair ({tuple(image0.shape[-2:])} px): "
                        "continuing on the CPU (slower)")
            self.model.to("cpu")
            self.device = "cpu"
            return self(image0, image1, use_amp, extra)
        raise SemSfmError(
            f"match: out of memory on the CPU with a single pair of {tuple(image0.shape[-2:])} px images "
            f"({type(err).__name__}); use a smaller --resize_max"
        ) from None

    def _forward(self, image0, image1, use_amp: bool, extra: dict | None = None) -> dict:
        import torch

        dev = self.device
        with torch.inference_mode(), torch.autocast(dev.split(":")[0], enabled=use_amp and dev.startswith("cuda")):
            return self.model({"image0": image0.to(dev), "image1": image1.to(dev), **(extra or {})})

    def _event(self, msg: str) -> None:
        logger.warning("match: %s", msg)
        self.events.append(msg)


def concat_outputs(a: dict, b: dict, offset: int) -> dict:
    """The outputs of two sub-batches as one (``b``'s batch indexes shifted by ``offset``)."""
    import torch

    out = {
        "keypoints0": torch.cat([a["keypoints0"].cpu(), b["keypoints0"].cpu()]),
        "keypoints1": torch.cat([a["keypoints1"].cpu(), b["keypoints1"].cpu()]),
        "confidence": torch.cat([a["confidence"].float().cpu(), b["confidence"].float().cpu()]),
        "batch_indexes": torch.cat([a["batch_indexes"].cpu(), b["batch_indexes"].cpu() + offset]),
    }
    out["fine_std"] = torch.cat([a["fine_std"].float().cpu(), b["fine_std"].float().cpu()])
    for k in ("coarse_features0", "coarse_features1"):
        if k in a and k in b:
            out[k] = torch.cat([a[k].float().cpu(), b[k].float().cpu()])
    fb: dict = {}
    for d in (a.get("fallbacks") or {}, b.get("fallbacks") or {}):
        for k, v in d.items():
            fb[k] = fb.get(k, 0) + int(v)
    out["fallbacks"] = fb
    return out


def release_memory() -> int | None:
    """Give the memory a finished stage freed back to the operating system: collect garbage, then, with glibc
    (Linux), ``malloc_trim(0)``. glibc keeps freed heap pages mapped, so without it a stage starts as large as
    the largest earlier stage left the process: after matching 315 pairs of 384x288 views the process held 597
    MB, 310 MB once trimmed. Returns the process's resident MB afterwards (Linux), else None."""
    import ctypes
    import gc
    import sys

    gc.collect()
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except (OSError, AttributeError):  # not glibc (musl): nothing to trim
            pass
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) // 1024
        except OSError:
            pass
    return None
