"""What the ``cell`` commands share: the parser that raises :class:`UsageError`, argument types, the
operator's confirmation before a real robot moves."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from vision.errors import CellError


class UsageError(CellError):
    """The command line itself is wrong (unknown option, missing argument)."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises instead of printing usage and exiting."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


def pose_arg(values: Sequence[str], what: str) -> np.ndarray:
    """The 4x4 pose of six numbers X Y Z ROLL PITCH YAW (mm, degrees) given to ``what``."""
    from vision.poses import pose_from_xyzrpy

    try:
        nums = [float(v) for v in values]
    except ValueError:
        raise UsageError(
            f"{what}: expected six numbers X Y Z ROLL PITCH YAW (mm, degrees), got {' '.join(values)}"
        ) from None
    if not np.all(np.isfinite(nums)):
        raise UsageError(f"{what}: values must be finite")
    return pose_from_xyzrpy(nums)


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
