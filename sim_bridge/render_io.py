"""Image outputs of a scenario: colour-mapped depth, RGB, and a top-down map (OpenCV)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from sim_bridge.camera import Frame
from sim_bridge.scenario_sim import ScenarioSim
from sim_bridge.world import COLOURS


def depth_to_colour(depth_m: np.ndarray, max_range_m: float) -> np.ndarray:
    """Depth as a BGR image, near = warm, far = cool (TURBO colour map, log scale)."""
    d = np.clip(depth_m, 0.1, max_range_m)
    x = np.log(d / 0.1) / math.log(max_range_m / 0.1)
    return cv2.applyColorMap(((1.0 - x) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def top_down_map(ss: ScenarioSim, px_per_m: float = 4.0, margin_m: float = 15.0) -> np.ndarray:
    """BGR map, north up: obstacles by category, geofence, drones, the camera frustum."""
    fence = ss.world.geofence
    x0, x1 = fence.x_min - margin_m, fence.x_max + margin_m
    y0, y1 = fence.y_min - margin_m, fence.y_max + margin_m
    w = int((y1 - y0) * px_per_m)
    h = int((x1 - x0) * px_per_m)

    def px(n: float, e: float) -> tuple[int, int]:
        return int((e - y0) * px_per_m), int((x1 - n) * px_per_m)

    img = np.zeros((h, w, 3), np.uint8)
    img[:] = COLOURS["ground"][::-1]
    order = {"road": 0, "car": 1, "tree": 2, "house": 3, "pole": 4, "cable": 5}
    for wm in sorted(ss.world.meshes, key=lambda m: order.get(m.category, -1)):
        if wm.category == "ground":
            continue
        verts = np.asarray(wm.mesh.vertices)
        pts = np.array([px(n, e) for n, e in verts[:, :2]], np.int32)
        colour = COLOURS[wm.colour][::-1]
        if wm.category == "cable":
            cv2.polylines(img, [np.ascontiguousarray(pts[:: max(1, len(pts) // 24)])], False,
                          colour, 1)
            continue
        hull = cv2.convexHull(pts)
        cv2.fillConvexPoly(img, hull, colour)
        cv2.polylines(img, [hull], True, (30, 30, 30), 1)
    cv2.rectangle(img, px(fence.x_max, fence.y_min), px(fence.x_min, fence.y_max), (0, 0, 255), 2)
    for v in ss.vehicles:
        n, e, _ = v.airframe.read_position_velocity()[:3]
        colour = (255, 80, 0) if v is ss.learner else (
            (0, 0, 230) if v is ss.target else (0, 160, 255))
        cv2.circle(img, px(n, e), max(3, int(1.0 * px_per_m)), colour, -1)
        cv2.putText(img, str(v.sysid), px(n + 2.0, e + 1.5), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1)
    n, e, _ = ss.learner.airframe.read_position_velocity()[:3]
    yaw = ss.learner.airframe.read_euler()[2]
    half = math.radians(ss.camera.config.hfov_deg) / 2
    reach = 30.0
    for a in (yaw - half, yaw + half):
        cv2.line(img, px(n, e), px(n + reach * math.cos(a), e + reach * math.sin(a)),
                 (255, 255, 0), 1)
    cv2.putText(img, f"{ss.scenario.name}  N up", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (255, 255, 255), 1)
    return img


def write_frame(out: Path, frame: Frame, max_range_m: float) -> list[Path]:
    """depth.png (colour-mapped), depth.npy (metres), rgb.png."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "depth.png", out / "depth.npy", out / "rgb.png"]
    cv2.imwrite(str(paths[0]), depth_to_colour(frame.depth_m, max_range_m))
    np.save(paths[1], frame.depth_m)
    assert frame.rgb is not None
    cv2.imwrite(str(paths[2]), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    return paths
