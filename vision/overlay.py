"""Drawing detections on the colour image, for people to check what the vision decided."""

from __future__ import annotations

import cv2
import numpy as np

from vision.detect import DetectionResult

_GREEN = (40, 220, 60)
_RED = (230, 50, 40)
_BLUE = (60, 140, 255)


def draw_detections(color_rgb: np.ndarray, result: DetectionResult, show_rejections: bool = True) -> np.ndarray:
    """A copy of ``color_rgb`` (H, W, 3 uint8 RGB) with the fitted rectangles drawn on it.

    Detections are green with their rank, material, size and yaw; rejected outlines are red (thin)
    with the reason, when ``show_rejections``.
    """
    img = np.ascontiguousarray(color_rgb.copy())
    h = img.shape[0]
    scale = max(0.4, h / 1440)
    thick = max(1, round(h / 480))
    if show_rejections:
        for rj in result.rejections:
            pts = np.round(rj.contour_px).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], True, _RED, 1, cv2.LINE_AA)
            x, y = np.round(rj.contour_px.mean(axis=0)).astype(int)
            cv2.putText(
                img, rj.reason[:40], (int(x) - 60, int(y)), cv2.FONT_HERSHEY_SIMPLEX, scale * 0.8, _RED, 1, cv2.LINE_AA
            )
    for rank, d in enumerate(result.detections, start=1):
        pts = np.round(d.corners_px * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], True, _GREEN, thick, cv2.LINE_AA, shift=4)
        c = d.corners_px.mean(axis=0)
        cv2.circle(img, (round(float(c[0])), round(float(c[1]))), 3 * thick, _BLUE, -1, cv2.LINE_AA)
        label = f"{rank}: {d.material} {d.length_mm:.1f}x{d.width_mm:.1f} {d.yaw_deg:+.2f}deg z={d.center[2]:.1f}"
        org = (int(c[0]) - 100, int(c[1]) - 8 * thick)
        cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
        cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, _GREEN, thick, cv2.LINE_AA)
    return img


def save_png(path, image_rgb: np.ndarray) -> None:
    """Write an RGB image as PNG (OpenCV writes BGR)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the image")
