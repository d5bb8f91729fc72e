"""Auto-labelling of simulator images (thesis Chapter III.4 / Appendix A).

The thesis labels a drone by projecting its world position into the camera: world -> body by
the yaw-pitch-roll rotation, body -> camera, pinhole projection with the camera matrix, the
origin moved to the image's top-left, and a label only when the point falls inside the field
of view. ``project_centre`` is that rule. A box needs the drone's extent as well; the renderer
knows which pixel shows which drone, so ``visible_boxes`` takes the tight box of the pixels
where each drone is the nearest surface: it is never larger than what can be seen, and a drone
hidden behind a house gets no label.

Boxes are pixel tuples ``(u0, v0, u1, v1)``: left, top, right, bottom, right/bottom exclusive.
"""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.camera import PinholeCamera
from sim_bridge.frames import Quat, quat_rotate_inverse

Box = tuple[int, int, int, int]

MIN_LABEL_PIXELS = 4
"""Fewest visible pixels of a drone for it to be labelled (a 2 x 2 px speck)."""


def project_centre(camera: PinholeCamera, point_ned: tuple[float, float, float],
                   pos_ned: tuple[float, float, float], q: Quat
                   ) -> tuple[float, float] | None:
    """Pixel (u, v) of a world point, top-left origin, or None outside the field of view.

    The thesis' chain written out: the point relative to the camera in the world (NED), into
    the body frame (FRD) by the inverse of the attitude, less the mount offset, into the
    camera frame (x right, y down, z forward; the mount's pitch), then u = fx x/z + cx,
    v = fy y/z + cy.
    """
    cfg = camera.config
    rel = (point_ned[0] - pos_ned[0], point_ned[1] - pos_ned[1], point_ned[2] - pos_ned[2])
    f, r, d = quat_rotate_inverse(q, rel)
    f -= cfg.offset_frd_m[0]
    r -= cfg.offset_frd_m[1]
    d -= cfg.offset_frd_m[2]
    p = math.radians(cfg.pitch_deg)
    # Undo the mount's nose-up pitch about the body's right axis.
    fc = math.cos(p) * f - math.sin(p) * d
    dc = math.sin(p) * f + math.cos(p) * d
    x_cam, y_cam, z_cam = r, dc, fc
    if z_cam <= 0.0:
        return None
    u = camera.fx * x_cam / z_cam + camera.cx
    v = camera.fy * y_cam / z_cam + camera.cy
    if not (0.0 <= u < cfg.width and 0.0 <= v < cfg.height):
        return None
    return u, v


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
