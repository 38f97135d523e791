"""``cell view RUN_DIR`` (a run's recording in Rerun's viewer) and ``cell report RUN_DIR`` (its one-page report)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cell.cli._common import UsageError


def register(sub) -> None:
    """Add ``view`` and ``report`` to the subcommands ``sub``."""
    v = sub.add_parser("view", help="open a run's recording (run.rrd) in Rerun's viewer")
    v.add_argument("run_dir", help="the run folder")
    v.set_defaults(func=_cmd_view)
    r = sub.add_parser("report", help="write a run's one-page report (report.html in its folder)")
    r.add_argument("run_dir", help="the run folder")
    r.set_defaults(func=_cmd_report)


def _run_dir(name: str) -> Path:
    folder = Path(name)
    if not folder.is_dir():
        raise UsageError(f"{name}: not a run folder (not a folder)")
    if not (folder / "events.jsonl").is_file():
        raise UsageError(f"{name}: not a run folder (no events.jsonl)")
    return folder


def _cmd_view(args: argparse.Namespace) -> int:
    import subprocess

    from cell.recording import INSTALL_HINT, available, display, record_folder, rerun_command, rrd_files

    folder = _run_dir(args.run_dir)
    if not available():
        raise UsageError(INSTALL_HINT)
    files = rrd_files(folder)
    if not files:  # a run made with --no-rrd, or without Rerun: recorded now from what its folder keeps
        print(f"{args.run_dir}: no recording yet; recording it from its folder (events, frames kept, overlays)")
        record_folder(folder)
        files = rrd_files(folder)
    if sys.platform.startswith("linux") and not display():
        names = " ".join(str(p) for p in files)
        raise UsageError(
            f"no display here to show Rerun's viewer on (DISPLAY, WAYLAND_DISPLAY): open {names} with `rerun` on a "
            "machine with a screen, or serve it to a browser with `rerun --serve-web` and the file"
        )
    try:
        return subprocess.run([rerun_command(), *map(str, files)], check=False).returncode
    except OSError as exc:
        raise UsageError(f"cannot start Rerun's viewer: {exc}") from None


def _cmd_report(args: argparse.Namespace) -> int:
    from cell.html_report import write_report

    out = write_report(_run_dir(args.run_dir))
    print(out)
    return 0
