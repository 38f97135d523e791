"""A run's report on one page: ``report.html`` in its folder, self-contained (every image inline), no server.

Made from what the run folder holds (``summary.json``, ``events.jsonl``, ``overlays/``, ``maps/``): the summary
figures, the plots (placement error by part, the print's alignment checks, a tape's width and thickness by
window, the machine's states over time; matplotlib), the overlays at the decisions (what was chosen, verified,
inspected), the deposit maps, the faults and what a resume did. ``cell report RUN_DIR`` writes it.

matplotlib is an optional extra (``pip install -e ".[view]"``), imported only here.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from vision.errors import CellError

#: At most this many overlays on the page (the decisions first), each at most this wide.
MAX_OVERLAYS = 24
IMAGE_WIDTH = 560


class ReportError(CellError):
    """The report cannot be made (not a run folder, matplotlib missing...)."""


def _events(folder: Path) -> list[dict]:
    out = []
    path = folder / "events.jsonl"
    if not path.is_file():
        return out
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if n == len(path.read_text().splitlines()):  # a last line cut short by a kill: the rest is whole
                continue
            raise ReportError(f"{path}:{n}: not a JSON line of an event log") from None
        if isinstance(rec, dict):
            out.append(rec)
    return out


def _png_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _image_uri(path: Path, width: int = IMAGE_WIDTH) -> str | None:
    """A PNG of the run as a JPEG data URI, at most ``width`` wide; None if it cannot be read."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    h, w = img.shape[:2]
    if w > width:
        img = cv2.resize(img, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii") if ok else None


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ReportError('the report needs matplotlib: pip install -e ".[view]"') from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v) or "none"
    return str(v)


def _figure(uri: str, caption: str) -> str:
    c = html.escape(caption)
    return f"<figure><img src='{uri}' alt='{c}'><figcaption>{c}</figcaption></figure>"


def _table(rows: list[tuple[str, object]]) -> str:
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(_fmt(v))}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _figures(summary: dict) -> list[tuple[str, object]]:
    rows: list[tuple[str, object]] = [
        ("recipe", summary.get("recipe")),
        ("state", summary.get("state")),
        ("robot", summary.get("robot")),
        ("camera", summary.get("camera")),
    ]
    if summary.get("planned"):
        rows += [("placed / planned", f"{summary.get('placed')} / {summary.get('planned')}")]
    rows += [("retries", summary.get("retries")), ("faults", summary.get("faults") or [])]
    if summary.get("resumed"):
        rows.append(("resumed from", summary["resumed"].get("from_state")))
        rows.append(("faults before the resume", summary["resumed"].get("earlier_faults") or []))
    rows += [("sim seconds", summary.get("sim_seconds")), ("wall seconds", summary.get("wall_seconds"))]
    ins = summary.get("inspect") or {}
    if ins.get("measured"):
        rows += [(f"inspect: {k}", ins[k]) for k in ("measured", "unseen", "error_mm", "yaw_error_deg") if k in ins]
    pr = summary.get("print")
    if pr:
        rows += [("print: moves", pr.get("moves")), ("print: extruded mm", pr.get("extruded_mm"))]
        for k in ("line_width_mm", "intersections", "map"):
            if k in pr:
                rows.append((f"print: {k}", pr[k]))
        al = pr.get("alignment") or {}
        rows += [
            (f"alignment: {k}", al[k])
            for k in ("offset_mm", "rotation_deg", "action", "detected_at_move", "happened_after_move", "corrected")
            if k in al
        ]
    for r in summary.get("inspections") or []:
        keys = (
            ("elements", "evaluated", "ranks")
            if r.get("inspect") == "fibre"
            else ("window_count", "width_mm", "thickness_mm", "lateral_offset_mm")
        )
        rows += [(f"{r.get('inspect')} (task {r.get('task')}): {k}", r.get(k)) for k in keys]
    t = summary.get("sim_truth") or {}
    for k in ("placement_error_mm", "yaw_error_deg", "height_error_mm", "map", "line_width_mm_mean"):
        if t.get(k) is not None and t.get(k) != {"mean": None, "max": None}:
            rows.append((f"sim truth: {k}", t[k]))
    if t.get("missing") or t.get("double_placed"):
        rows += [("sim truth: missing", t.get("missing")), ("sim truth: double placed", t.get("double_placed"))]
    return rows


def _plots(plt, events: list[dict], summary: dict) -> list[tuple[str, str]]:
    """(caption, data URI) of each plot the run has data for."""
    out = []
    insp = [e for e in events if e.get("event") == "inspected" and e.get("along_mm") is not None]
    if insp:
        fig, ax = plt.subplots(figsize=(7, 3))
        err = [math.hypot(e["along_mm"], e["across_mm"]) for e in insp]
        labels = [f"{e.get('material', '')}\n#{e.get('target')}" for e in insp]
        ax.bar(range(len(err)), err, color="#3a7bd5")
        ax.set_xticks(range(len(err)), labels, fontsize=7)
        ax.set_ylabel("placement error, mm (Inspect)")
        ax.set_title("placement error by part, as the camera measured it")
        out.append(("Placement error of each part placed (Inspect's measurement)", _png_uri(fig)))
        plt.close(fig)
    checks = [c for e in events if e.get("event") == "line_printed" for c in e.get("checks") or []]
    if checks:
        fig, ax = plt.subplots(figsize=(7, 3))
        moves = [c["move"] for c in checks]
        for key, colour in (("dx_mm", "#d62728"), ("dy_mm", "#2ca02c"), ("rotation_deg", "#9467bd")):
            ax.plot(moves, [c[key] for c in checks], ".-", label=key, color=colour, lw=0.8, ms=3)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("move")
        ax.set_title("print alignment checks: offset of the material seen against the plan")
        ax.legend(fontsize=8)
        out.append(("Alignment checks of the print (offset and turn seen at each check)", _png_uri(fig)))
        plt.close(fig)
    for r in summary.get("inspections") or []:
        windows = r.get("windows") or []
        if r.get("inspect") == "tape" and windows:
            fig, ax = plt.subplots(figsize=(7, 3))
            t0 = [w["t0"] for w in windows]
            ax.plot(t0, [np.nan if w["width_mm"] is None else w["width_mm"] for w in windows], "o-", label="width mm")
            ax2 = ax.twinx()
            thick = [np.nan if w["thickness_mm"] is None else w["thickness_mm"] for w in windows]
            ax2.plot(t0, thick, "s--", color="#ff7f0e", label="thickness mm")
            ax.set_xlabel("window start, s")
            ax.set_ylabel("width, mm")
            ax2.set_ylabel("thickness, mm")
            ax.set_title(f"tape (task {r.get('task')}): width and thickness by window")
            out.append((f"Tape geometry by window (task {r.get('task')})", _png_uri(fig)))
            plt.close(fig)
    states = [(e.get("sim_s", 0.0), e.get("dest")) for e in events if e.get("event") == "transition"]
    if len(states) > 1:
        names = list(dict.fromkeys(s for _, s in states))
        fig, ax = plt.subplots(figsize=(7, 0.4 * len(names) + 1))
        ax.step([t for t, _ in states], [names.index(s) for _, s in states], where="post", color="#444")
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.set_xlabel("sim time, s")
        ax.set_title("the machine's states over the run")
        out.append(("States of the machine over the run", _png_uri(fig)))
        plt.close(fig)
    return out


def _overlays(folder: Path, events: list[dict]) -> list[tuple[str, Path]]:
    """The overlays of the decisions (chosen, verified, inspected, calibrated...), in the run's order."""
    ov = folder / "overlays"
    if not ov.is_dir():
        return []
    files = sorted(ov.glob("*.png"), key=lambda p: p.stat().st_mtime)
    captures = {e.get("name"): e for e in events if e.get("event") == "capture"}
    decided = [p for p in files if (captures.get(p.stem) or {}).get("decision", True)]
    chosen = decided[:MAX_OVERLAYS]
    return [(p.stem, p) for p in chosen]


def _faults(events: list[dict], summary: dict) -> str:
    items = []
    came_from = ""
    for e in events:
        kind = e.get("event")
        when = datetime.fromtimestamp(float(e.get("time", 0.0)), timezone.utc).strftime("%H:%M:%S UTC")
        if kind == "transition" and e.get("dest") == "Fault":
            came_from = str(e.get("source"))
        if kind == "fault":
            where, reason = html.escape(came_from or str(e.get("state"))), html.escape(str(e.get("reason")))
            items.append(f"<li class=fault>{when}: fault in {where}: {reason}</li>")
        elif kind == "resume":
            items.append(
                f"<li class=resume>{when}: resumed from {html.escape(str(e.get('from_state')))} with "
                f"{e.get('placed')} placed (robot {html.escape(str(e.get('robot')))})</li>"
            )
        elif kind == "release_resolved":
            what = "found placed" if e.get("placed") else "not there (lost): another is picked"
            items.append(f"<li>{when}: a release in doubt looked at: target {e.get('target')} {what}</li>")
        elif isinstance(e.get("warning"), str):
            items.append(f"<li class=warn>{when}: {html.escape(e['warning'])}</li>")
    res = summary.get("resumed")
    if res:
        items.append(
            f"<li>this attempt resumed from {html.escape(str(res.get('from_state')))}; the faults before it: "
            f"{html.escape(_fmt(res.get('earlier_faults')))}</li>"
        )
    return "<ul>" + "".join(items) + "</ul>" if items else "<p>No faults.</p>"


_STYLE = """
body{font:14px/1.4 system-ui,sans-serif;margin:24px auto;max-width:1180px;color:#222}
h1{font-size:22px;margin-bottom:4px} h2{font-size:17px;border-bottom:1px solid #ddd;padding-bottom:3px;margin-top:28px}
table{border-collapse:collapse;font-size:13px} th{text-align:left;font-weight:600;padding:2px 14px 2px 0;
color:#555;vertical-align:top} td{padding:2px 0}
.grid{display:flex;flex-wrap:wrap;gap:12px} figure{margin:0} figure img{max-width:570px}
.overlays figure img{max-width:370px} figcaption{font-size:12px;color:#555}
.fault{color:#b00} .warn{color:#a60} .state-Done{color:#070} .state-Fault{color:#b00}
code{background:#f4f4f4;padding:1px 4px}
"""


def write_report(run_dir: str | Path) -> Path:
    """Write ``report.html`` in the run folder ``run_dir`` (module docstring); returns its path."""
    folder = Path(run_dir)
    if not folder.is_dir() or not (folder / "events.jsonl").is_file():
        raise ReportError(f"{folder}: not a run folder (no events.jsonl)")
    summary: dict = {}
    if (folder / "summary.json").is_file():
        try:
            summary = json.loads((folder / "summary.json").read_text())
        except json.JSONDecodeError as exc:
            raise ReportError(f"{folder / 'summary.json'}: not JSON ({exc})") from None
    events = _events(folder)
    plt = _pyplot()
    parts = [f"<!doctype html><html><head><meta charset=utf-8><title>cell run {html.escape(folder.name)}</title>"]
    parts.append(f"<style>{_STYLE}</style></head><body>")
    state = str(summary.get("state", "unfinished"))
    made = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts.append(
        f"<h1>{html.escape(str(summary.get('recipe', folder.name)))}: "
        f"<span class=state-{html.escape(state)}>{html.escape(state)}</span></h1>"
    )
    parts.append(f"<p>Run folder <code>{html.escape(str(folder.resolve()))}</code>, report made {made}.</p>")
    parts.append(
        "<h2>Summary</h2>" + (_table(_figures(summary)) if summary else "<p>No summary: the run did not end.</p>")
    )
    plots = _plots(plt, events, summary)
    if plots:
        parts.append("<h2>Plots</h2><div class=grid>")
        parts += [
            f"<figure><img src='{uri}' alt='{html.escape(c)}'><figcaption>{html.escape(c)}</figcaption></figure>"
            for c, uri in plots
        ]
        parts.append("</div>")
    parts.append("<h2>Faults and resumes</h2>" + _faults(events, summary))
    maps = sorted((folder / "maps").glob("*.png")) if (folder / "maps").is_dir() else []
    if maps:
        parts.append("<h2>Deposit maps</h2><div class=grid>")
        for p in maps:
            uri = _image_uri(p, 380)
            if uri:
                parts.append(_figure(uri, p.stem))
        parts.append("</div>")
    overlays = _overlays(folder, events)
    if overlays:
        parts.append("<h2>Overlays at the decisions</h2><div class='grid overlays'>")
        for name, p in overlays:
            uri = _image_uri(p)
            if uri:
                parts.append(_figure(uri, name))
        parts.append("</div>")
    rrd = sorted(folder.glob("run*.rrd"))
    if rrd:
        names = ", ".join(f"<code>{html.escape(p.name)}</code>" for p in rrd)
        parts.append(
            f"<h2>Recording</h2><p>{names}: <code>cell view {html.escape(str(folder))}</code> opens it in Rerun.</p>"
        )
    parts.append("</body></html>\n")
    out = folder / "report.html"
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("".join(parts))
    tmp.replace(out)
    return out
