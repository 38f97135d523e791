"""Start-up cost of the one-frame commands: ``cell detect`` and ``cell inspect fibre``, as JSON.

For each command, on a frame the sim renders (a pickup zone for ``detect``; a 1920 x 1080 frame of about 2000
elements of a twill panel for ``inspect fibre``):

- ``imports_s``: the imports the command's process makes, as ``python -X importtime`` reports them (the sum of
  the top-level imports' cumulative times; median over the repeats);
- ``process_s``: the command as a whole process, interpreter start, imports and outputs included (median);
- ``in_process_s``: the same command line run by ``cell.cli.main`` in a process that has already imported
  everything (median, after one warm-up call): what the command costs without its start-up;
- ``start_up_s``: ``process_s - in_process_s`` (issue 21's target: within 0.3 s).

``--base REV`` (default ``eeffca7``, the last commit before issue 21's start-up work) runs the same in a
temporary worktree of that revision, side by side (``"base"`` beside ``"head"``). One core
(``OMP_NUM_THREADS=1``)::

    .venv/bin/python bench/startup.py [--repeats N] [--base REV | --no-base]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import looking_down, np  # first: it limits numpy to one thread

from drivers.world.layout import random_pickup_scene
from drivers.world.render import DepthNoise, Renderer
from drivers.world.textile import flat_panel
from vision.camera import intrinsics
from vision.poses import pose_from_xyzrpy

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"start_up_s": 0.3, "detect_imports_s": 0.4}
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def frames(tmp: Path) -> dict[str, list[str]]:
    """The two commands' arguments (after ``cell``), on frames written into ``tmp``."""
    sizes = {"cladding_long": (300.0, 100.0, 20.0), "cladding_short": (200.0, 100.0, 20.0)}
    scene = random_pickup_scene(sizes, 10, 0, area=(-650, -360, 650, 360), stack_probability=0.2, gap_mm=10)
    Renderer(scene).render(looking_down(0, 0, 1000), seed=0).frame.save(tmp / "pickup.npz")
    (tmp / "materials.yaml").write_text(
        "materials:\n" + "".join(f"  {n}: {{size: [{a:g}, {b:g}, {c:g}]}}\n" for n, (a, b, c) in sizes.items())
    )
    panel = flat_panel("twill", 20.0, size_mm=(700.0, 500.0))
    K = intrinsics(1364.0, 1364.0, 959.5, 539.5)
    fibre = panel.render(pose_from_xyzrpy([500, 0, 425, 180, 0, 0]), K, 1920, 1080, noise=DepthNoise(), rng=0)
    fibre.save(tmp / "textile.npz")
    lo, hi = panel.footprint_box()
    pad = np.array([0.0, 0.0, 3.0])
    space = [*(np.asarray(lo) - pad), *(np.asarray(hi) + pad)]
    return {
        "detect": ["detect", str(tmp / "pickup.npz"), "--materials", str(tmp / "materials.yaml")],
        "inspect_fibre": [
            *("inspect", "fibre", str(tmp / "textile.npz"), "-o", str(tmp / "fibre_out")),
            *("--space", *(f"{v:g}" for v in space), "--json"),
        ],
    }


def _imports_s(out: str) -> float:
    """The sum of the top-level imports' cumulative times in ``-X importtime`` output, s."""
    total = 0
    for line in out.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _, cumulative, name = line.split("|")
        if name.startswith(" ") and not name.startswith("  "):  # one space: imported by the script itself
            total += int(cumulative)
    return total / 1e6


def in_process(code: Path, commands: dict[str, list[str]], repeats: int) -> dict[str, float]:
    """Each command run by ``cell.cli.main`` in one process of ``code``'s tree, warm: median seconds."""
    script = (
        "import json, sys, time, contextlib, io\n"
        "from cell.cli import main\n"
        "cmds, n = json.loads(sys.argv[1]), int(sys.argv[2])\n"
        "out = {}\n"
        "for name, argv in cmds.items():\n"
        "    ts = []\n"
        "    for k in range(n + 1):\n"
        "        t0 = time.perf_counter()\n"
        "        with contextlib.redirect_stdout(io.StringIO()):\n"
        "            assert main(argv) == 0, argv\n"
        "        ts.append(time.perf_counter() - t0)\n"
        "    out[name] = sorted(ts[1:])[len(ts[1:]) // 2]\n"
        "print(json.dumps(out))\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", script, json.dumps(commands), str(repeats)],
        cwd=code,
        env={**ENV, "PYTHONPATH": str(code)},
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(run.stdout)


def measure(code: Path, commands: dict[str, list[str]], repeats: int) -> dict:
    """The figures of the module docstring for the tree at ``code``."""
    warm = in_process(code, commands, repeats)
    out = {}
    for name, argv in commands.items():
        whole, imports = [], []
        for _ in range(repeats):
            cmd = [sys.executable, "-m", "cell.cli", *argv]
            t0 = time.perf_counter()
            subprocess.run(cmd, cwd=code, env={**ENV, "PYTHONPATH": str(code)}, capture_output=True, check=True)
            whole.append(time.perf_counter() - t0)
            run = subprocess.run(
                [sys.executable, "-X", "importtime", "-m", "cell.cli", *argv],
                cwd=code,
                env={**ENV, "PYTHONPATH": str(code)},
                capture_output=True,
                text=True,
                check=True,
            )
            imports.append(_imports_s(run.stderr))
        process_s = float(np.median(whole))
        out[name] = {
            "imports_s": round(float(np.median(imports)), 3),
            "process_s": round(process_s, 3),
            "in_process_s": round(warm[name], 3),
            "start_up_s": round(process_s - warm[name], 3),
        }
    return out


@contextlib.contextmanager
def worktree(rev: str):
    """A temporary detached worktree of ``rev``, removed afterwards."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "base"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(path), rev], cwd=ROOT, check=True)
        try:
            yield path
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=ROOT, check=False)


def main(repeats: int = 5, base: str | None = "eeffca7") -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        with contextlib.redirect_stdout(io.StringIO()):
            commands = frames(Path(tmp))
        result = {"benchmark": "startup", "repeats": repeats, "targets": TARGETS}
        result["head"] = measure(ROOT, commands, repeats)
        if base:
            with worktree(base) as path:
                result["base"] = {"rev": base, **measure(path, commands, repeats)}
    head = result["head"]
    result["met"] = {
        "detect_imports": head["detect"]["imports_s"] <= TARGETS["detect_imports_s"],
        "start_up": all(v["start_up_s"] <= TARGETS["start_up_s"] for v in head.values()),
    }
    return result


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--base", default="eeffca7", help="revision to measure beside this tree (default eeffca7)")
    p.add_argument("--no-base", action="store_true", help="measure this tree only")
    a = p.parse_args()
    print(json.dumps(main(a.repeats, None if a.no_base else a.base)))
