"""Depth rendering of the static world in C (``raster.c``), the camera's default renderer.

Casting one ray per pixel through open3d's scene cost ~4.7 ms a 256 x 144 frame on one core,
the largest part of a Counter3D step after the physics. ``raster.c`` tests the same pixel rays
against only the triangles whose projection can cover them (most of the world is outside the
view), in double precision: the same nearest surface and range as the ray caster, to float32
rounding, except where a pixel's ray grazes an edge shared by two surfaces
(tests/test_world.py measures the agreement). Where the module cannot be built (no compiler)
``available()`` is False and the camera casts rays through open3d as before.
"""

from __future__ import annotations

import os
from types import ModuleType

import numpy as np

from sim_bridge import native

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "raster.c")
MODULE_NAME = "sim_bridge._raster"

_module: ModuleType | None = None
_error: str | None = None


def load() -> ModuleType | None:
    """The compiled module, or None (reason in ``unavailable_reason()``)."""
    global _module, _error
    if _module is not None or _error is not None:
        return _module
    _module, _error = native.try_load(lambda: native.build(SOURCE, "counterdrone-raster"),
                                      MODULE_NAME)
    return _module


def available() -> bool:
    return load() is not None


def unavailable_reason() -> str | None:
    load()
    return _error


class RasterScene:
    """Triangles of a set of meshes with, per triangle, its mesh (geometry id) and unit
    normal; vertices rounded to float32 as open3d's scene holds them, then kept in double."""

    def __init__(self, meshes: list[tuple[np.ndarray, np.ndarray]]) -> None:
        verts, tris, gids, groups = [], [], [], []
        offset = first = 0
        for gid, (v, t) in enumerate(meshes):
            v = np.asarray(v, np.float32).astype(np.float64).reshape(-1, 3)
            t = np.asarray(t, np.int64).reshape(-1, 3)
            verts.append(v)
            tris.append(t + offset)
            gids.append(np.full(len(t), gid, np.int32))
            if len(t):
                used = v[np.unique(t)]
                lo, hi = used.min(axis=0), used.max(axis=0)
                centre = (lo + hi) / 2.0
                radius = float(np.linalg.norm(used - centre, axis=1).max()) * (1 + 1e-9) + 1e-6
                groups.append((first, len(t), *centre, radius))
            first += len(t)
            offset += len(v)
        self.groups = np.ascontiguousarray(np.array(groups, np.float64).reshape(-1, 6))
        """Per mesh: (first triangle, count, bounding-sphere centre, radius), for culling."""
        self.vertices = np.ascontiguousarray(np.concatenate(verts) if verts
                                             else np.zeros((0, 3)), np.float64)
        self.triangles = np.ascontiguousarray(np.concatenate(tris) if tris
                                              else np.zeros((0, 3), np.int64), np.int32)
        self.geometry_ids = np.concatenate(gids) if gids else np.zeros(0, np.int32)
        v = self.vertices
        a, b, c = (v[self.triangles[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        self.normals = (n / np.where(norm > 0.0, norm, 1.0)).astype(np.float32)
        self.geometry_ids_or_sky = np.append(self.geometry_ids, -1).astype(np.int16)
        """Geometry id by triangle, then -1 (sky): indexed by a hit, -1 reads sky."""
        self._lambert: tuple[bytes, np.ndarray] | None = None

    def lambert(self, to_sun: np.ndarray) -> np.ndarray:
        """|normal . to_sun| by triangle, then 0 for no hit (cached per light direction)."""
        key = np.asarray(to_sun, np.float32).tobytes()
        if self._lambert is None or self._lambert[0] != key:
            lam = np.abs(self.normals @ np.asarray(to_sun, np.float32))
            self._lambert = (key, np.append(lam, np.float32(0.0)).astype(np.float32))
        return self._lambert[1]

    def render(self, r_wc: np.ndarray, t: np.ndarray, fx: float, fy: float, cx: float,
               cy: float, window: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(range along each pixel's ray, float32, inf for none; triangle hit, int32, -1 for
        none), both flat over the window (top, left, height, width)."""
        module = load()
        if module is None:
            raise RuntimeError(f"raster unavailable: {_error}")
        top, left, h, w = window
        depth = np.empty(h * w, np.float32)
        hit = np.empty(h * w, np.int32)
        module.rasterize(self.vertices, self.triangles,
                         tuple(float(x) for x in np.asarray(r_wc, float).ravel()),
                         tuple(float(x) for x in np.asarray(t, float).ravel()),
                         fx, fy, cx, cy, top, left, h, w, depth, hit, self.groups)
        return depth, hit
