"""``cell report RUN_DIR``: one self-contained page, opened in headless Chromium with every image loaded."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from helpers import MINI

from cell.cli import main

pytest.importorskip("matplotlib")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: Counts the page's images, and those that did not load, once the page has loaded (written into the DOM).
PROBE = (
    "<script>window.addEventListener('load', () => { const imgs = [...document.images];"
    " document.body.dataset.images = imgs.length;"
    " document.body.dataset.broken = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).length; });</script>"
)


def _loaded(page: Path, tmp_path: Path) -> tuple[int, int]:
    """(images, images that did not load) of the page as headless Chromium shows it."""
    probed = tmp_path / f"probed-{page.name}"
    probed.write_text(page.read_text().replace("</body>", PROBE + "</body>"))
    out = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=5000",
            f"--user-data-dir={tmp_path / 'chromium'}",
            "--dump-dom",
            probed.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    m = re.search(r'<body data-images="(\d+)" data-broken="(\d+)"', out.stdout)
    assert m, out.stdout[:500] + out.stderr[-2000:]
    return int(m.group(1)), int(m.group(2))


def _report(run: Path, capsys) -> Path:
    capsys.readouterr()
    assert main(["report", str(run)]) == 0
    page = Path(capsys.readouterr().out.strip())
    assert page == run / "report.html"
    return page


def _run_dir(tmp_path: Path) -> Path:
    (run,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    return run


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (apt-get install chromium)")
def test_the_report_of_a_faulted_run_loads_whole_and_names_the_fault(tmp_path, capsys):
    argv = [
        "run",
        MINI,
        "--sim",
        "--json",
        "--no-rrd",
        "--fault",
        "robot_disconnect@1",
        "--runs",
        str(tmp_path / "runs"),
    ]
    assert main(argv) == 1
    run = _run_dir(tmp_path)
    page = _report(run, capsys)
    text = page.read_text()
    assert "fault in " in text and "connection to the robot dropped" in text
    assert "src='http" not in text and 'src="http' not in text  # nothing fetched: every image inline
    images, broken = _loaded(page, tmp_path)
    assert images == text.count("<img ") >= 1 and broken == 0
    # the check can fail: a page with an image that does not decode is seen to have one broken
    bad = tmp_path / "bad.html"
    bad.write_text(text.replace("</body>", "<img src='data:image/png;base64,AAAA'></body>"))
    assert _loaded(bad, tmp_path) == (images + 1, 1)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (apt-get install chromium)")
def test_the_report_of_a_resumed_run_has_its_plots_overlays_and_what_the_resume_did(tmp_path, capsys):
    argv = ["run", MINI, "--sim", "--json", "--fault", "robot_disconnect@8", "--runs", str(tmp_path / "runs")]
    assert main(argv) == 1
    run = _run_dir(tmp_path)
    assert main(["resume", str(run), "--json", "--no-rrd"]) == 0
    page = _report(run, capsys)
    text = page.read_text()
    assert "resumed from Fault" in text
    assert "Placement error of each part placed" in text and "States of the machine" in text
    overlays = len(list((run / "overlays").glob("*.png")))
    assert overlays >= 4 and "Overlays at the decisions" in text
    assert "cell view " in text  # the recording (the first attempt's) and how to open it
    images, broken = _loaded(page, tmp_path)
    assert broken == 0 and images == text.count("<img ") >= 2 + min(overlays, 24)


def test_a_folder_that_is_not_a_run_is_bad_input(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "not a run folder (no events.jsonl)" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "nowhere")]) == 2
    assert "not a run folder (not a folder)" in capsys.readouterr().err
