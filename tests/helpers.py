"""Shared test helpers: simulated scenes and views (the sim is the fake, never a mock)."""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from drivers.world.scene import Box, Scene
from vision.materials import Material
from vision.poses import pose_from_xyzrpy

CLADDING = {"cladding_long": (300.0, 100.0, 20.0), "cladding_short": (200.0, 100.0, 20.0)}


def cladding_materials() -> list[Material]:
    return [Material(name, *size, 8.0) for name, size in CLADDING.items()]


def box(material: str, x: float, y: float, yaw: float, z: float = 0.0, color=(196, 160, 112)) -> Box:
    return Box(CLADDING[material], pose_from_xyzrpy([x, y, z, 0, 0, yaw]), color, material)


def looking_down(x: float = 0.0, y: float = 0.0, height: float = 1000.0, yaw: float = 0.0) -> np.ndarray:
    """Camera pose straight above (x, y) at `height` mm, image x axis along base `yaw` degrees."""
    return pose_from_xyzrpy([x, y, height, 180, 0, 0]) @ pose_from_xyzrpy([0, 0, 0, 0, 0, -yaw])


def scene_of(*boxes: Box, table_z: float = 0.0) -> Scene:
    return Scene(boxes=list(boxes), table_z=table_z, materials=dict(CLADDING))


MINI = "tests/data/mini_panel.yaml"
SPANDREL = "recipes/spandrel_panel.yaml"


def sim_cell(tmp_path, recipe: str = MINI, seed: int = 3, faults: list[str] | None = None):
    """A run context over a fresh simulated cell for ``recipe``: (ctx, world, store)."""
    from cell.run import sim_context
    from cell.runs import RunStore
    from drivers.world.build import build_sim
    from drivers.world.faults import FaultPlan
    from recipes.loader import load_recipe
    from states.context import Progress

    loaded = load_recipe(recipe)
    world = build_sim(loaded, seed, FaultPlan.parse(faults))
    store = RunStore(tmp_path / "run", frames="none")
    ctx = sim_context(loaded, world, store, Progress(), seed)
    return ctx, world, store


def events(store) -> list[dict]:
    import json

    store._events.flush()
    return [json.loads(line) for line in (store.path / "events.jsonl").read_text().splitlines()]


@contextlib.contextmanager
def cli_process(command: list[str], cwd: str | Path) -> Iterator[subprocess.Popen]:
    """A command-line process started with its output piped (text); killed if it still runs when the block ends,
    and its pipes closed."""
    proc = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
