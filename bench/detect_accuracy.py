"""Detection accuracy on simulated frames with the D435 noise model, scored by the sim's ground truth.

- overview: random pickup tables (10 parts, some stacked) seen from 1000 mm; found / fully visible,
  false positives, centre and yaw errors of the fully visible parts;
- verification: for every fully visible part, the camera 450 mm above it with its x axis along the
  part's long axis (the paper's rotated verification, as the Verify state does); the errors of single
  frames and of the mean of three.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

from _common import MATERIALS, SIZES, looking_down  # first: it limits numpy to one thread
import numpy as np

from drivers.world.layout import random_pickup_scene, score_detections, visible_parts
from drivers.world.render import Renderer
from vision.detect import detect_materials
from vision.poses import axis_angle_difference_deg


def _stats(values) -> dict:
    v = np.asarray(values, float)
    return {"mean": round(float(v.mean()), 4), "max": round(float(v.max()), 4), "n": int(v.size)}


def main(seeds: int) -> dict:
    t_start = time.perf_counter()
    found = visible = fp = 0
    over_c, over_y = [], []
    ver_c, ver_y, ver3_c, ver3_y, ver_missed = [], [], [], [], 0
    for seed in range(seeds):
        scene = random_pickup_scene(SIZES, 10, seed)
        renderer = Renderer(scene)
        render = renderer.render(looking_down(0, 0, 1000), seed=seed)
        dets = detect_materials(render.frame, MATERIALS).detections
        truth = visible_parts(scene, render)
        score = score_detections(truth, dets)
        fp += score.false_positives
        over_c += score.centre_errors_mm
        over_y += score.yaw_errors_deg
        for p in truth:
            if not p.fully_visible:
                continue
            visible += 1
            found += p.index in score.matched
            # verification: camera 450 mm above the top face, x axis along the long axis
            cam = looking_down(p.center[0], p.center[1], p.center[2] + 450.0, p.yaw_deg)
            estimates = []
            for k in range(3):
                view = renderer.render(cam, seed=1000 * seed + 10 * p.index + k)
                cands = [
                    d
                    for d in detect_materials(view.frame, MATERIALS).detections
                    if np.linalg.norm(d.center[:2] - p.center[:2]) < 10 and d.material == p.material
                ]
                if not cands:
                    ver_missed += 1
                    continue
                d = cands[0]
                estimates.append((d.center, d.yaw_deg))
                ver_c.append(float(np.linalg.norm(d.center - p.center)))
                ver_y.append(axis_angle_difference_deg(p.yaw_deg, d.yaw_deg))
            if estimates:
                c = np.mean([e[0] for e in estimates], axis=0)
                yaw = float(np.mean([e[1] for e in estimates]))
                ver3_c.append(float(np.linalg.norm(c - p.center)))
                ver3_y.append(axis_angle_difference_deg(p.yaw_deg, yaw))
    return {
        "benchmark": "detect_accuracy",
        "seeds": seeds,
        "overview_1000mm": {
            "found": found,
            "fully_visible": visible,
            "found_fraction": round(found / max(visible, 1), 4),
            "false_positives": fp,
            "centre_error_mm": _stats(over_c),
            "yaw_error_deg": _stats(over_y),
        },
        "verification_450mm": {
            "single_frame": {"centre_error_mm": _stats(ver_c), "yaw_error_deg": _stats(ver_y), "missed": ver_missed},
            "mean_of_3": {"centre_error_mm": _stats(ver3_c), "yaw_error_deg": _stats(ver3_y)},
        },
        "wall_s": round(time.perf_counter() - t_start, 1),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    print(json.dumps(main(ap.parse_args().seeds)))
