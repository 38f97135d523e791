"""Where a run's wall time goes: a sampler of the main thread's stack, as py-spy samples, without its install.

Every ``interval_s`` a background thread reads the main thread's current stack (``sys._current_frames``) and
charges the interval to the first of the project's files found from the innermost frame outwards:

- ``render``: the sim camera and the renderers (``drivers/sim/camera.py``, ``drivers/world/render.py``,
  ``drivers/world/raster.py``, ``drivers/world/textile.py``): drawing a frame, or waiting for the render
  threads to finish one;
- ``vision``: ``vision/`` (detection, verification, placement, maps, inspections);
- ``store``: the run folder (``cell/runs.py``, ``cell/journal.py``, ``cell/recording.py``): the event log,
  checkpoints, frames handed to the writer thread, the recording;
- ``sim``: the rest of the simulated cell (``drivers/world/``, ``drivers/sim/``): motion, physics, truth;
- ``machine``: everything else: the states, the machine, the cell's wiring, the libraries they call.

A sample costs a few microseconds; at the default 2 ms the run is slowed by well under 1 %.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_RENDER = ("drivers/sim/camera.py", "drivers/world/render.py", "drivers/world/raster.py", "drivers/world/textile.py")
_STORE = ("cell/runs.py", "cell/journal.py", "cell/recording.py")
CATEGORIES = ("render", "vision", "store", "sim", "machine")


def _category(rel: str) -> str | None:
    if rel.startswith(_RENDER):
        return "render"
    if rel.startswith("vision/"):
        return "vision"
    if rel.startswith(_STORE):
        return "store"
    if rel.startswith(("drivers/world/", "drivers/sim/")):
        return "sim"
    return None


class StackSampler:
    """``with StackSampler() as s: ...`` then ``s.split()``: seconds of the main thread's wall time by category."""

    def __init__(self, interval_s: float = 0.002) -> None:
        self.interval_s = interval_s
        self.counts = dict.fromkeys(CATEGORIES, 0)
        self._root = str(ROOT) + "/"
        self._cache: dict[str, str | None] = {}
        self._stop = threading.Event()
        self._main = threading.main_thread().ident
        self._thread = threading.Thread(target=self._sample, name="stack-sampler", daemon=True)
        self.wall_s = 0.0

    def _file_category(self, filename: str) -> str | None:
        if filename not in self._cache:
            rel = filename[len(self._root) :] if filename.startswith(self._root) else ""
            self._cache[filename] = _category(rel) if rel else None
        return self._cache[filename]

    def _sample(self) -> None:
        while not self._stop.wait(self.interval_s):
            frame = sys._current_frames().get(self._main)
            category = None
            while frame is not None and category is None:
                category = self._file_category(frame.f_code.co_filename)
                frame = frame.f_back
            self.counts[category or "machine"] += 1

    def __enter__(self) -> StackSampler:
        self._t0 = time.perf_counter()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.wall_s = time.perf_counter() - self._t0

    def split(self) -> dict[str, float]:
        """Each category's share of the wall time, in seconds (the shares of the samples, times the wall time)."""
        total = sum(self.counts.values()) or 1
        return {k: round(self.wall_s * n / total, 2) for k, n in self.counts.items()}
