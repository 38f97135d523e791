"""Playback rate of recordings through the RealSense driver (depth aligned to colour, Frames out), as JSON.

For 848x480 and 1280x720: a 300-frame recording of the analytic scene is made with the software device
(noise-free, and with the sim's depth and colour noise, which compresses far worse), then played through
the unmodified driver, non-real-time, to the end of the file. Frames per second = frames delivered /
wall time from ``connect`` to the end. Median of three playbacks each.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from _common import np  # first: it limits numpy to one thread

from drivers.realsense import RealSenseCamera, StreamSettings
from makers.rs_recording import SynthCamera, analytic_scene, overview_pose, record


def _play(path: Path, w: int, h: int) -> tuple[int, float]:
    t0 = time.perf_counter()
    cam = RealSenseCamera(recording=path, settings=StreamSettings(width=w, height=h))
    cam.connect()
    n = sum(1 for _ in cam.frames())
    dt = time.perf_counter() - t0
    cam.close()
    return n, dt


def main(n_frames: int = 300, repeats: int = 3) -> dict:
    out: dict = {"benchmark": "realsense_playback", "frames_per_recording": n_frames, "results": []}
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((848, 480), (1280, 720)):
            for noisy in (False, True):
                path = Path(tmp) / f"{w}x{h}_{'noisy' if noisy else 'clean'}.db3"
                record(
                    path,
                    analytic_scene("boxes"),
                    overview_pose(),
                    n_frames=n_frames,
                    camera=SynthCamera(width=w, height=h),
                    noise_seed=1 if noisy else None,
                )
                runs = [_play(path, w, h) for _ in range(repeats)]
                fps = [n / dt for n, dt in runs]
                out["results"].append(
                    {
                        "size": f"{w}x{h}",
                        "frames": "noisy" if noisy else "noise-free",
                        "file_mb": round(path.stat().st_size / 1e6, 1),
                        "frames_delivered": [n for n, _ in runs],
                        "fps_median": round(float(np.median(fps)), 1),
                        "fps_range": [round(min(fps), 1), round(max(fps), 1)],
                    }
                )
                path.unlink()
    return out


if __name__ == "__main__":
    print(json.dumps(main(*(int(a) for a in sys.argv[1:]))))
