"""Observation builders of the thesis environments, as pure functions on numpy arrays.

Depth images are encoded as *nearness*: ``255 * (1 - min(d, R) / R)``, so near obstacles are
bright and sky / far space is black, and a detection box painted white (255) stands out as
"the target is here" (thesis Chapter VI paints the detected box white on the depth image).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from sim_bridge.camera import PinholeCamera
from sim_bridge.camera import depth_to_nearness as depth_to_nearness  # re-exported
from sim_bridge.frames import Quat


def center_crop(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """The central height x width window (thesis: 20 x 100 of the 256 x 144 depth image)."""
    h, w = img.shape[:2]
    if height > h or width > w:
        raise ValueError(f"crop {height}x{width} larger than image {h}x{w}")
    top = (h - height) // 2
    left = (w - width) // 2
    return img[top:top + height, left:left + width]


def track_angle_bar(width: int, psi_rad: float, rows: int = 10, bar_width: int = 3
                    ) -> np.ndarray:
    """White strip (rows x width) with a black bar_width x rows bar at a column linear in the
    track angle psi in [-pi, pi]: left edge at -pi, centred at 0, right edge at +pi."""
    strip = np.full((rows, width), 255, np.uint8)
    col = bar_column(width, psi_rad, bar_width)
    strip[:, col:col + bar_width] = 0
    return strip


def bar_column(width: int, psi_rad: float, bar_width: int = 3) -> int:
    """First column of the track-angle bar (the inverse map is linear)."""
    psi = min(max(psi_rad, -math.pi), math.pi)
    return int(round((psi + math.pi) / (2.0 * math.pi) * (width - bar_width)))


def grid_thickness(distance_m: float, threshold_m: float, max_thickness: int = 3) -> int:
    """Line thickness of the geofence grid: 0 beyond threshold, growing to max at the wall."""
    if distance_m >= threshold_m:
        return 0
    closeness = 1.0 - max(distance_m, 0.0) / threshold_m
    return 1 + int(closeness * (max_thickness - 1) + 0.5)


def draw_geofence_grid(img: np.ndarray, horizontal_m: float, threshold_m: float,
                       spacing_px: int = 10, top_m: float = math.inf,
                       bottom_m: float = math.inf, band_threshold_m: float | None = None
                       ) -> np.ndarray:
    """Overlay a white grid when a wall is within threshold_m (thicker when closer); a white
    band on top when the ceiling is close and at the bottom when the ground/floor is close."""
    out = img.copy()
    t = grid_thickness(horizontal_m, threshold_m)
    h, w = out.shape[:2]
    if t:
        for x in range(spacing_px // 2, w, spacing_px):
            out[:, max(0, x - t // 2):x - t // 2 + t] = 255
        for y in range(spacing_px // 2, h, spacing_px):
            out[max(0, y - t // 2):y - t // 2 + t, :] = 255
    bt = band_threshold_m if band_threshold_m is not None else threshold_m
    tt = grid_thickness(top_m, bt)
    if tt:
        out[: 2 * tt, :] = 255
    tb = grid_thickness(bottom_m, bt)
    if tb:
        out[h - 2 * tb:, :] = 255
    return out


def projected_box(camera: PinholeCamera, target_ned: tuple[float, float, float],
                  pos_ned: tuple[float, float, float], q: Quat, half_size_m: float = 0.3,
                  half_height_m: float = 0.1) -> tuple[int, int, int, int] | None:
    """Pixel box (u0, v0, u1, v1) of the target's 3D bounding box, clipped to the image, or
    None when the target's centre is not in view (the thesis' auto-labelling rule; the
    detector's labels are the tight box of the visible pixels, ``detection.labels``)."""
    n, e, d = target_ned
    _, _, centre_in = camera.project(np.array([target_ned]), pos_ned, q)
    if not centre_in[0]:
        return None
    corners = np.array([[n + sx * half_size_m, e + sy * half_size_m, d + sz * half_height_m]
                        for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    uv, z, _ = camera.project(corners, pos_ned, q)
    uv = uv[z > 0]
    w, h = camera.config.width, camera.config.height
    u0, v0 = np.floor(uv.min(axis=0)).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int)
    return max(0, u0), max(0, v0), min(w, u1), min(h, v1)


def scale_box(box: tuple[int, int, int, int], src_wh: tuple[int, int],
              dst_wh: tuple[int, int]) -> tuple[int, int, int, int]:
    sx = dst_wh[0] / src_wh[0]
    sy = dst_wh[1] / src_wh[1]
    u0, v0, u1, v1 = box
    return (int(math.floor(u0 * sx)), int(math.floor(v0 * sy)),
            max(int(math.ceil(u1 * sx)), int(math.floor(u0 * sx)) + 1),
            max(int(math.ceil(v1 * sy)), int(math.floor(v0 * sy)) + 1))


def paint_box(img: np.ndarray, box: tuple[int, int, int, int], dart_circles: bool = False
              ) -> np.ndarray:
    """Fill the box white (Chapter VI); with dart_circles, black concentric rings inside
    (Chapter VII DRL-2D)."""
    out = img.copy()
    u0, v0, u1, v1 = box
    out[v0:v1, u0:u1] = 255
    if dart_circles:
        cu, cv = (u0 + u1) // 2, (v0 + v1) // 2
        r = max(1, min(u1 - u0, v1 - v0) // 2)
        for k in range(1, 4):
            cv2.circle(out, (cu, cv), max(1, r * k // 4), 0, 1)
    return out


def resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
