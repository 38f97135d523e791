"""What the ``cell`` commands share: the parser that raises :class:`UsageError`, argument types (every
number range-checked: finite, and within what the option can mean), the operator's confirmation before a
real robot moves, and the one way JSON is printed (strict: no NaN)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from vision.errors import CellError

#: Poses on the command line: positions within a kilometre (mm), angles within ten turns (degrees).
MAX_POSITION_MM = 1e6
MAX_ANGLE_DEG = 3600.0
#: Seeds are 32-bit (what NumPy's legacy generators take).
MAX_SEED = 2**32 - 1


class UsageError(CellError):
    """The command line itself is wrong (unknown option, missing argument)."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises instead of printing usage and exiting."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


def pose_arg(values: Sequence[str], what: str) -> np.ndarray:
    """The 4x4 pose of six numbers X Y Z ROLL PITCH YAW (mm, degrees) given to ``what``: positions within
    :data:`MAX_POSITION_MM`, angles within :data:`MAX_ANGLE_DEG`."""
    from vision.poses import pose_from_xyzrpy

    try:
        nums = [float(v) for v in values]
    except ValueError:
        raise UsageError(
            f"{what}: expected six numbers X Y Z ROLL PITCH YAW (mm, degrees), got {' '.join(values)[:80]}"
        ) from None
    if not np.all(np.isfinite(nums)):
        raise UsageError(f"{what}: values must be finite")
    if max(abs(v) for v in nums[:3]) > MAX_POSITION_MM:
        raise UsageError(f"{what}: X Y Z must be within +-{MAX_POSITION_MM:g} mm")
    if max(abs(v) for v in nums[3:]) > MAX_ANGLE_DEG:
        raise UsageError(f"{what}: ROLL PITCH YAW must be within +-{MAX_ANGLE_DEG:g} degrees")
    return pose_from_xyzrpy(nums)


def number(
    lo: float | None = None,
    hi: float | None = None,
    *,
    above: bool = False,
    integer: bool = False,
) -> Callable[[str], float | int]:
    """An argparse ``type``: a finite number (an integer with ``integer``) at least ``lo`` (above it with
    ``above``) and at most ``hi``; anything else is refused with a message saying the range."""

    def fmt(x: float | None, none: str) -> str:
        if x is None:
            return none
        return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else f"{x:g}"

    span = f"{'(' if above else '['}{fmt(lo, '-inf')}, {fmt(hi, 'inf')}]"

    def parse(text: str) -> float | int:
        try:
            v: float | int = int(text, 10) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text[:40]!r} is not {'an integer' if integer else 'a number'}"
            ) from None
        if not math.isfinite(v) or (lo is not None and (v <= lo if above else v < lo)) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{text[:40]} is not in {span}")
        return v

    parse.__name__ = "integer" if integer else "number"  # argparse names the type in its messages
    return parse


#: ``--seed``: an integer in [0, 2**32 - 1].
seed_arg = number(0, MAX_SEED, integer=True)


def runs_folder(text: str) -> str:
    """``--runs``: a folder, or a path where one can be made (no file in the way)."""
    p = Path(text)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                raise argparse.ArgumentTypeError(f"{text[:80]}: {q} is not a folder")
            break
    return text


def short_text(limit: int) -> Callable[[str], str]:
    """An argparse ``type``: a text of at most ``limit`` characters."""

    def parse(text: str) -> str:
        if len(text) > limit or "\0" in text:
            raise argparse.ArgumentTypeError(f"{text[:40]}...: longer than {limit} characters")
        return text

    parse.__name__ = "text"
    return parse


def print_json(obj: object) -> None:
    """Print ``obj`` as one line of strict JSON (NaN and infinities as null: :func:`cell.runs.json_text`)."""
    from cell.runs import json_text

    print(json_text(obj))


def pose_json(T: np.ndarray) -> dict:
    """A pose as ``{"x", "y", "z", "roll", "pitch", "yaw"}`` (mm, degrees, rounded to 3 decimals)."""
    from vision.poses import pose_to_xyzrpy

    return dict(
        zip(("x", "y", "z", "roll", "pitch", "yaw"), (round(float(v), 3) for v in pose_to_xyzrpy(T)), strict=True)
    )


def speed_scale(text: str) -> float:
    """``--speed-scale``: a number in (0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < v <= 1.0:
        raise argparse.ArgumentTypeError(f"{v} is not in (0, 1]")
    return v


def time_scale(text: str) -> float:
    """``--time-scale``: a number in [0, 100]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= v <= 100.0:
        raise argparse.ArgumentTypeError(f"{v} is not in [0, 100]")
    return v


def confirm(what: str, yes: bool) -> None:
    """Ask the operator at the terminal before a real robot moves, unless ``--yes``."""
    if yes:
        return
    if not sys.stdin.isatty():
        raise UsageError(f"{what} Refusing without confirmation: pass --yes")
    print(f"{what} Keep clear of the cell and a hand on the emergency stop.", file=sys.stderr)
    if input("Type yes to continue: ").strip().lower() != "yes":
        raise UsageError("not confirmed; nothing was moved")
