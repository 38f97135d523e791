"""The run store: one folder per run with its event log, artifacts, checkpoint and summary.

``runs/<time>-<recipe>/``: ``events.jsonl`` (one JSON object a line, flushed after each), ``frames/``
(captured frames, the ``.npz`` frame format), ``overlays/`` (detections drawn, PNG),
``checkpoint.json`` (what is done, written atomically), ``summary.json``; inspections add their own
folders (``fibre/``: element tables, mesh, FEA fragment; ``tape/``: profile recordings and windows).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import time
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from vision.errors import CellError
from vision.frame import Frame
from vision.overlay import save_png

#: Which captured frames a run keeps: every one, those a decision was taken on, or none (overlays are
#: always kept). A 1280x720 frame is about 3 MB.
FRAME_POLICIES = ("all", "decisions", "none")


def finite_json(v: Any) -> Any:
    """``v`` as plain JSON data: NumPy arrays and numbers as lists and numbers, paths as text, tuples as lists,
    mapping keys as text, and every NaN or infinite number as ``None`` (``null``), so that the text
    :func:`json_text` makes of it is strict JSON (``allow_nan=False``), which every reader accepts."""
    if isinstance(v, dict):
        return {k if isinstance(k, str) else str(finite_json(k)): finite_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_json(x) for x in v]
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, int):
        return v
    if isinstance(v, np.ndarray):
        return finite_json(v.tolist())
    if isinstance(v, np.generic):
        return finite_json(v.item())
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def _plain(v: Any) -> Any:
    """What the JSON encoder cannot take itself, as what it can (the fast path of :func:`json_text`)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def json_text(obj: Any, indent: int | None = None) -> str:
    """Strict JSON text of ``obj`` (:func:`finite_json`): what the cell writes everywhere (summaries, event
    logs, checkpoints, ``--json`` outputs).

    Without ``indent``, the standard library's C encoder takes ``obj`` as it is, NumPy values and paths turned
    into plain ones as it meets them; only data holding a NaN or an infinity, or a mapping key that is not
    text, goes through :func:`finite_json` (a walk in Python, several times slower). The text is the same (keys
    ``True``, ``False`` and ``None`` aside, which the encoder spells ``true``, ``false`` and ``null``).
    """
    if indent is None:
        try:
            return json.dumps(obj, allow_nan=False, default=_plain)
        except (ValueError, TypeError):
            pass  # a NaN or an infinity (ValueError), a key the encoder refuses (TypeError): the slow path
    return json.dumps(finite_json(obj), indent=indent, allow_nan=False)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as strict JSON (:func:`json_text`) at ``path``, atomically (a temporary file, then a
    rename)."""
    text = json_text(obj, indent=1) + "\n"
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class RunError(CellError):
    """A run cannot be started or resumed (not a run folder, finished already, no sim for hardware...)."""


class RunFolderBusy(CellError):
    """Another process owns the run folder (a run or a resume of it is going on)."""


class RunLock:
    """The exclusive ownership of a run folder: ``fcntl.flock`` on its ``run.lock``, which holds the owner's PID.

    Held by a run and by a resume for their whole life, so two processes never drive one cell from one
    folder; the kernel releases it when the owner exits, however it exits.
    """

    NAME = "run.lock"

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / self.NAME
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise RunFolderBusy(
                f"{folder}: the run folder is in use by another process (PID {owner}); "
                "wait for it to end, or stop it, before resuming"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock
            self._fd = None


class RunStore:
    """Writes one run's folder, which it owns (:class:`RunLock`) until :meth:`close`. ``clock`` gives the
    cell's time (simulated in a dry run)."""

    def __init__(self, path: Path, frames: str = "decisions", lock: RunLock | None = None, recorder=None) -> None:
        """``recorder``: a :class:`cell.recording.Recorder` that gets every event, frame and overlay (``run.rrd``);
        it is closed with the store."""
        if frames not in FRAME_POLICIES:
            raise ValueError(f"frames must be one of {FRAME_POLICIES}, got {frames!r}")
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.lock = lock or RunLock(self.path)
        (self.path / "frames").mkdir(parents=True, exist_ok=True)
        (self.path / "overlays").mkdir(parents=True, exist_ok=True)
        self._events = open(self.path / "events.jsonl", "a", buffering=1)
        self.frames = frames
        self.state = ""
        self.clock = lambda: 0.0
        # frames and overlays are compressed and written by one background thread while the run goes
        # on (zlib and PNG encoding release the GIL); close() waits for them
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="run-writer")
        self._pending: list[Future] = []
        self.recorder = recorder

    @classmethod
    def create(cls, root: Path, recipe_name: str, **kw) -> RunStore:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", recipe_name)[:60]
        Path(root).mkdir(parents=True, exist_ok=True)
        for k in range(1, 1000):
            path = Path(root) / (f"{stamp}-{slug}" if k == 1 else f"{stamp}-{slug}-{k}")
            try:
                path.mkdir()  # atomic: of runs started at once, each gets a folder of its own
            except FileExistsError:
                continue
            return cls(path, **kw)
        raise RunFolderBusy(f"{root}: no free run folder name for {stamp}-{slug}")

    def event(self, kind: str, **data: Any) -> None:
        rec = {
            "time": round(time.time(), 3),
            "sim_s": round(float(self.clock()), 3),
            "state": self.state,
            "event": kind,
        }
        rec.update(data)
        self._events.write(json_text(rec) + "\n")
        self._events.flush()
        if self.recorder is not None:
            self.recorder.event(rec)

    def transition(self, t: dict) -> None:
        self.state = t["state"]
        self.event("transition", trigger=t["trigger"], source=t["source"], dest=t["state"])

    def save_frame(self, name: str, frame: Frame, decision: bool = True) -> str:
        """Write a captured frame under ``frames/`` as the policy says; returns its path in the run or ''."""
        kept = not (self.frames == "none" or (self.frames == "decisions" and not decision))
        if self.recorder is not None:  # its pose always, its images when the run keeps it
            self.recorder.frame(name, frame, kept, float(self.clock()))
        if not kept:
            return ""
        rel = Path("frames") / f"{name}.npz"
        self._submit(frame.save, self.path / rel)
        return str(rel)

    def save_image(self, name: str, rgb: np.ndarray) -> str:
        rel = Path("overlays") / f"{name}.png"
        self._submit(save_png, self.path / rel, rgb)
        if self.recorder is not None:
            self.recorder.image(name, rgb, float(self.clock()))
        return str(rel)

    def save_text(self, name: str, text: str) -> str:
        """Write a text artifact (a table, a mesh, an FEA fragment) at ``name`` within the run, atomically."""
        p = self.path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, p)
        return name

    def artifact_path(self, name: str) -> Path:
        """Where an artifact that its writer saves itself (a recording) goes; its folder exists."""
        p = self.path / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def _submit(self, fn, *args) -> None:
        done = [f for f in self._pending if f.done()]
        still = [f for f in self._pending if not f.done()]
        while len(still) > 8:  # keep at most a few frames waiting in memory
            f = still.pop(0)
            f.exception()  # waits
            done.append(f)
        self._pending = [*still, self._writer.submit(fn, *args)]
        for f in done:  # a write error surfaces now, not at the end of the run, and once (it leaves _pending)
            f.result()

    def flush(self) -> None:
        """Wait for the artifacts being written; raises the first write error (each error is raised once)."""
        pending, self._pending = self._pending, []
        errors = [e for e in (f.exception() for f in pending) if e is not None]
        if errors:
            raise errors[0]

    def write_json(self, name: str, obj: Any) -> Path:
        p = self.path / name
        write_json_atomic(p, obj)
        return p

    def close(self) -> None:
        """Wait for the artifacts being written, then release the folder. A write error not raised before is
        reported once, as an ``artifact_write_failed`` event, not raised: the run's end (its summary) is
        already written and must not be lost to it."""
        try:
            pending, self._pending = self._pending, []
            for f in pending:
                exc = f.exception()
                if exc is not None:
                    try:
                        self.event("artifact_write_failed", error=f"{type(exc).__name__}: {exc}")
                    except (OSError, ValueError):
                        pass  # the event log itself cannot be written: nothing more to report it in
        finally:
            self._writer.shutdown(wait=True)
            self._events.close()
            try:
                if self.recorder is not None:
                    self.recorder, recorder = None, self.recorder
                    recorder.close()
            finally:
                self.lock.release()
