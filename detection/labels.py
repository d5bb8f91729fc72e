"""Auto-labelling of simulator images (thesis Chapter III.4 / Appendix A).

The thesis labels a drone by projecting its world position into the camera: world -> body by
the yaw-pitch-roll rotation, body -> camera, pinhole projection with the camera matrix, the
origin moved to the image's top-left, and a label only when the point falls inside the field
of view. That chain is ``PinholeCamera.project`` (tests check it against the thesis' steps
written out). A box needs the drone's extent as well; the renderer knows which pixel shows
which drone, so ``visible_boxes`` takes the tight box of the pixels where each drone is the
nearest surface: never larger than what can be seen, and a drone hidden behind a house gets
no label. (The environments' ground-truth box, ``observations.projected_box``, is the
projection of a 0.6 x 0.6 x 0.2 m box around the target instead: a little taller than these
labels, so a box from the detector is a little flatter than a ground-truth one.)

Boxes are pixel tuples ``(u0, v0, u1, v1)``: left, top, right, bottom, right/bottom exclusive.
"""

from __future__ import annotations

import numpy as np

Box = tuple[int, int, int, int]

MIN_LABEL_PIXELS = 4
"""Fewest visible pixels of a drone for it to be labelled (a 2 x 2 px speck)."""


def visible_boxes(drone_index: np.ndarray, count: int,
                  min_pixels: int = MIN_LABEL_PIXELS) -> list[Box | None]:
    """Tight box of the pixels showing each of drones 0..count-1 (a rendered frame's
    ``drone_index``), None for a drone with fewer than ``min_pixels`` visible pixels."""
    out: list[Box | None] = []
    for k in range(count):
        vs, us = np.nonzero(drone_index == k)
        if len(us) < min_pixels:
            out.append(None)
            continue
        out.append((int(us.min()), int(vs.min()), int(us.max()) + 1, int(vs.max()) + 1))
    return out


def to_yolo(box: Box, width: int, height: int) -> tuple[float, float, float, float]:
    """(cx, cy, w, h) normalised to the image: the YOLO/darknet label format."""
    u0, v0, u1, v1 = box
    return ((u0 + u1) / 2.0 / width, (v0 + v1) / 2.0 / height, (u1 - u0) / width,
            (v1 - v0) / height)


def from_yolo(cx: float, cy: float, w: float, h: float, width: int, height: int) -> Box:
    """Pixel box of a normalised YOLO label (rounded to the nearest pixel edges)."""
    u0 = round((cx - w / 2.0) * width)
    v0 = round((cy - h / 2.0) * height)
    u1 = round((cx + w / 2.0) * width)
    v1 = round((cy + h / 2.0) * height)
    return (max(0, u0), max(0, v0), min(width, u1), min(height, v1))
