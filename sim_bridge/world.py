"""The neighbourhood: procedural, seeded world geometry as open3d triangle meshes.

Everything is in the local NED frame (z down; the ground is the plane z = 0, heights are
negative z). Each mesh carries a category; the categories that a drone can hit are
``COLLIDABLE`` (roads are part of the ground). Geometry queries (ray casting for the cameras,
distance for collisions) go through one ``open3d.t.geometry.RaycastingScene`` built once per
world; drones, which move, are handled by ``sim_bridge.camera`` and ``sim_bridge.events``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from sim_bridge import raster
from sim_bridge.raster import RasterScene

CATEGORIES = ("ground", "road", "house", "tree", "car", "pole", "cable")
COLLIDABLE = ("house", "tree", "car", "pole", "cable")
OBSTACLE_COUNT_CATEGORIES = ("house", "tree", "car", "pole", "cable")

def as_tensor(a: np.ndarray) -> o3d.core.Tensor:
    """numpy -> open3d tensor (shares memory where it can)."""
    return o3d.core.Tensor(np.ascontiguousarray(a))  # type: ignore[call-overload]


# Display colours (RGB 0-255) by category; "sky" for rays that hit nothing, "drone" for drones.
COLOURS: dict[str, tuple[int, int, int]] = {
    "ground": (96, 140, 70),
    "road": (70, 70, 74),
    "house": (200, 170, 140),
    "roof": (150, 60, 50),
    "tree": (40, 110, 45),
    "trunk": (100, 70, 40),
    "car": (40, 80, 170),
    "pole": (120, 110, 100),
    "cable": (30, 30, 30),
    "drone": (20, 20, 20),
    "rotor": (200, 200, 200),
    "sky": (150, 190, 235),
}


@dataclass(frozen=True)
class Geofence:
    """An axis-aligned box the drones must stay inside (NED metres, altitudes positive up)."""

    x_min: float = -5.0
    """North limits, m (thesis Chapter V: x in [-5, 150])."""
    x_max: float = 150.0
    y_min: float = -70.0
    """East limits, m (thesis: y in [-70, 20])."""
    y_max: float = 20.0
    floor_alt_m: float = 0.0
    """Lowest allowed altitude of the CG above ground, m (0: only the ground stops you)."""
    ceiling_alt_m: float = 40.0
    """Highest allowed altitude, m."""

    def violation(self, north: float, east: float, down: float) -> str | None:
        """Which wall a point is beyond (x_min, x_max, y_min, y_max, floor, ceiling), if any."""
        alt = -down
        if north < self.x_min:
            return "x_min"
        if north > self.x_max:
            return "x_max"
        if east < self.y_min:
            return "y_min"
        if east > self.y_max:
            return "y_max"
        if alt > self.ceiling_alt_m:
            return "ceiling"
        if self.floor_alt_m > 0.0 and alt < self.floor_alt_m:
            return "floor"
        return None

    def distances(self, north: float, east: float, down: float) -> tuple[float, ...]:
        """Distances to (x_min, x_max, y_min, y_max, floor, ceiling), m (thesis dg_*)."""
        alt = -down
        return (north - self.x_min, self.x_max - north, east - self.y_min, self.y_max - east,
                alt - self.floor_alt_m, self.ceiling_alt_m - alt)


@dataclass(frozen=True)
class NeighbourhoodLayout:
    """Parameters of the procedural suburb; counts are upper bounds (placement can fail)."""

    houses_per_row: int = 8
    """Houses in each row along the main road."""
    rows: int = 2
    """House rows: 1 (south side only) to 4 (two on each side)."""
    trees: int = 40
    cars: int = 10
    poles: int = 6
    """Power poles along the main road, joined by sagging cables."""
    road_half_width_m: float = 4.0
    """The main road runs along x with its centre line at y = 0."""
    cross_roads_x: tuple[float, ...] = (50.0, 100.0)
    """North positions of cross roads (along y)."""


@dataclass(frozen=True)
class BoxObstacle:
    """An explicit box obstacle from a scenario file."""

    category: str
    north_m: float
    east_m: float
    size_x_m: float
    size_y_m: float
    height_m: float
    yaw_deg: float = 0.0


@dataclass
class WorldMesh:
    """One piece of geometry with its category (and a shading colour key)."""

    category: str
    colour: str
    mesh: o3d.geometry.TriangleMesh


@dataclass
class World:
    """Static geometry, categories, geofence, and the query scene."""

    geofence: Geofence
    meshes: list[WorldMesh] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    footprints: list[tuple[str, float, float, float]] = field(default_factory=list)
    """(category, north, east, radius) of every collidable object, for layout checks."""

    def __post_init__(self) -> None:
        self._scene: o3d.t.geometry.RaycastingScene | None = None
        self._raster: RasterScene | None = None
        self._obstacle_boxes: tuple[np.ndarray, np.ndarray] | None = None
        self._obstacle_scene: o3d.t.geometry.RaycastingScene | None = None
        self._obstacle_cats: list[str] = []
        self.geometry_category: list[str] = []
        self.geometry_colour: np.ndarray = np.zeros((0, 3), np.float32)

    def add(self, category: str, mesh: o3d.geometry.TriangleMesh, colour: str | None = None
            ) -> None:
        if category not in CATEGORIES:
            raise ValueError(f"unknown category {category!r}")
        self.meshes.append(WorldMesh(category, colour or category, mesh))
        self._scene = None
        self._raster = None
        self._obstacle_boxes = None
        self._obstacle_scene = None

    def index_geometries(self) -> None:
        """Category and colour by geometry id (the index in ``meshes``)."""
        self.geometry_category = [wm.category for wm in self.meshes]
        self.geometry_colour = np.array([COLOURS[wm.colour] for wm in self.meshes],
                                        np.float32).reshape(-1, 3) / 255.0

    @property
    def scene(self) -> o3d.t.geometry.RaycastingScene:
        """The ray-casting scene of all static meshes (built on first use)."""
        if self._scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            for k, wm in enumerate(self.meshes):
                gid = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(wm.mesh))
                assert gid == k
            self.index_geometries()
            self._scene = scene
        return self._scene

    @property
    def raster_scene(self) -> RasterScene:
        """The same meshes for the compiled renderer (built on first use); geometry ids as
        in ``scene``."""
        if self._raster is None:
            self._raster = RasterScene([(np.asarray(wm.mesh.vertices),
                                         np.asarray(wm.mesh.triangles)) for wm in self.meshes])
            self.index_geometries()
        return self._raster

    def obstacle_counts(self) -> dict[str, int]:
        return {c: self.counts.get(c, 0) for c in OBSTACLE_COUNT_CATEGORIES}

    @property
    def obstacle_scene(self) -> o3d.t.geometry.RaycastingScene:
        """A scene of the collidable meshes only, for distance queries."""
        if self._obstacle_scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            self._obstacle_cats = []
            for wm in self.meshes:
                if wm.category in COLLIDABLE:
                    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(wm.mesh))
                    self._obstacle_cats.append(wm.category)
            self._obstacle_scene = scene
        return self._obstacle_scene

    def nearest_obstacle(self, points_ned: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Distance (m) from each point to the nearest collidable surface, and its category.

        The ground and roads are not obstacles here: ground contact is the airframe's.
        With no obstacles the distance is inf and the category "none".
        """
        pts = np.asarray(points_ned, np.float32).reshape(-1, 3)
        scene = self.obstacle_scene
        if not self._obstacle_cats:
            return np.full(len(pts), np.inf), ["none"] * len(pts)
        res = scene.compute_closest_points(as_tensor(pts))
        dist = np.linalg.norm(res["points"].numpy() - pts, axis=1)
        cats = [self._obstacle_cats[g] for g in res["geometry_ids"].numpy()]
        return dist, cats

    def obstacle_distance_lower_bound(self, points_ned: np.ndarray) -> np.ndarray:
        """A lower bound on ``nearest_obstacle``'s distance for each point, far cheaper: the
        distance to the nearest collidable mesh's axis-aligned bounding box (0 inside one;
        inf with no obstacles)."""
        pts = np.asarray(points_ned, float).reshape(-1, 3)
        if self._obstacle_boxes is None:
            boxes = [np.asarray(wm.mesh.vertices) for wm in self.meshes
                     if wm.category in COLLIDABLE and len(wm.mesh.vertices)]
            # float32 vertices as the query scene holds them, widened a hair for rounding
            lo = np.array([b.astype(np.float32).min(axis=0) for b in boxes]).reshape(-1, 3)
            hi = np.array([b.astype(np.float32).max(axis=0) for b in boxes]).reshape(-1, 3)
            self._obstacle_boxes = (np.ascontiguousarray(lo.astype(float) - 1e-4),
                                    np.ascontiguousarray(hi.astype(float) + 1e-4))
        lo, hi = self._obstacle_boxes
        if not len(lo):
            return np.full(len(pts), np.inf)
        module = raster.load()
        if module is not None:
            out = np.empty(len(pts))
            module.box_distance(lo, hi, np.ascontiguousarray(pts), out)
            return out
        gap = np.maximum(np.maximum(lo[None] - pts[:, None], pts[:, None] - hi[None]), 0.0)
        return np.sqrt((gap * gap).sum(axis=2)).min(axis=1)

    def inside_obstacle(self, points_ned: np.ndarray) -> np.ndarray:
        """True for points inside a closed collidable mesh (houses, trees, cars, poles)."""
        pts = np.asarray(points_ned, np.float32).reshape(-1, 3)
        scene = self.obstacle_scene
        if not self._obstacle_cats:
            return np.zeros(len(pts), bool)
        occ = scene.compute_occupancy(as_tensor(pts))
        return occ.numpy() > 0.5


# -- primitive builders (NED: z down, objects stand on z = 0) ------------------------------
def _box(n: float, e: float, sx: float, sy: float, h: float, yaw: float = 0.0,
         base: float = 0.0) -> o3d.geometry.TriangleMesh:
    """Box centred at (n, e) with footprint sx by sy, from altitude base to base + h."""
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, h)
    m.translate((-sx / 2, -sy / 2, 0.0))
    m.vertices = o3d.utility.Vector3dVector(np.asarray(m.vertices) * (1.0, 1.0, -1.0))
    m.triangles = o3d.utility.Vector3iVector(np.asarray(m.triangles)[:, ::-1])
    if yaw:
        m.rotate(_rz(yaw), center=(0.0, 0.0, 0.0))
    m.translate((n, e, -base))
    return m


def _roof(n: float, e: float, sx: float, sy: float, wall_h: float, roof_h: float,
          yaw: float = 0.0) -> o3d.geometry.TriangleMesh:
    """Pitched (gable) roof: a triangular prism with its ridge along x."""
    hx, hy = sx / 2, sy / 2
    z0, z1 = -wall_h, -(wall_h + roof_h)
    v = np.array([[-hx, -hy, z0], [hx, -hy, z0], [hx, hy, z0], [-hx, hy, z0],
                  [-hx, 0.0, z1], [hx, 0.0, z1]])
    t = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [0, 4, 3], [1, 2, 5],
                  [0, 3, 2], [0, 2, 1]])
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    if yaw:
        m.rotate(_rz(yaw), center=(0.0, 0.0, 0.0))
    m.translate((n, e, 0.0))
    return m


def _cylinder(p0: np.ndarray, p1: np.ndarray, radius: float, resolution: int = 8
              ) -> o3d.geometry.TriangleMesh:
    """Cylinder between two NED points."""
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    m = o3d.geometry.TriangleMesh.create_cylinder(radius, length, resolution=resolution, split=1)
    # open3d's cylinder is centred on the origin along +z.
    z = np.array([0.0, 0.0, 1.0])
    u = axis / length
    m.rotate(_rotation_between(z, u), center=(0.0, 0.0, 0.0))
    m.translate((p0 + p1) / 2)
    return m


def _sphere(c: np.ndarray, r: float, resolution: int = 6) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=resolution)
    m.translate(c)
    return m


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def _quad(x0: float, x1: float, y0: float, y1: float, z: float) -> o3d.geometry.TriangleMesh:
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    t = np.array([[0, 2, 1], [0, 3, 2]])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))


# -- the procedural suburb -----------------------------------------------------------------
def build_world(geofence: Geofence, layout: NeighbourhoodLayout | None, seed: int,
                boxes: tuple[BoxObstacle, ...] = ()) -> World:
    """Ground plane, then (when layout is given) roads, houses, trees, cars, poles, cables."""
    rng = np.random.default_rng(seed)
    w = World(geofence)
    margin = 60.0
    gx0, gx1 = geofence.x_min - margin, geofence.x_max + margin
    gy0, gy1 = geofence.y_min - margin, geofence.y_max + margin
    w.add("ground", _quad(gx0, gx1, gy0, gy1, 0.0))
    counts = dict.fromkeys(OBSTACLE_COUNT_CATEGORIES, 0)
    if layout is not None:
        _suburb(w, layout, rng, counts, (gx0, gx1, gy0, gy1))
    for b in boxes:
        w.add(b.category, _box(b.north_m, b.east_m, b.size_x_m, b.size_y_m, b.height_m,
                               math.radians(b.yaw_deg)))
        counts[b.category] = counts.get(b.category, 0) + 1
        w.footprints.append((b.category, b.north_m, b.east_m,
                             0.5 * math.hypot(b.size_x_m, b.size_y_m)))
    w.counts = counts
    return w


def _free(w: World, n: float, e: float, r: float, roads: list[tuple[float, float, float, float]]
          ) -> bool:
    for _, fn, fe, fr in w.footprints:
        if math.hypot(n - fn, e - fe) < r + fr + 0.5:
            return False
    for x0, x1, y0, y1 in roads:
        if x0 - r < n < x1 + r and y0 - r < e < y1 + r:
            return False
    return True


def _suburb(w: World, lay: NeighbourhoodLayout, rng: np.random.Generator,
            counts: dict[str, int], extent: tuple[float, float, float, float]) -> None:
    gx0, gx1, gy0, gy1 = extent
    fence = w.geofence
    hw = lay.road_half_width_m
    roads = [(gx0, gx1, -hw, hw)]
    w.add("road", _quad(gx0, gx1, -hw, hw, -0.01))
    for x in lay.cross_roads_x:
        roads.append((x - hw, x + hw, gy0, gy1))
        w.add("road", _quad(x - hw, x + hw, gy0, gy1, -0.01))
    # House rows: front yards of 5 m between road edge and house.
    row_offsets = [-(hw + 10.0), hw + 10.0, -(hw + 32.0), hw + 32.0][: max(1, min(4, lay.rows))]
    x_span = (fence.x_min + 10.0, fence.x_max - 5.0)
    for off in row_offsets:
        if not fence.y_min - 20.0 < off < fence.y_max + 20.0:
            continue
        xs = np.linspace(x_span[0], x_span[1], lay.houses_per_row)
        for x in xs:
            sx, sy = rng.uniform(8.0, 12.0), rng.uniform(7.0, 10.0)
            n = float(x + rng.uniform(-2.0, 2.0))
            e = float(off + rng.uniform(-1.0, 1.0))
            r = 0.5 * math.hypot(sx, sy)
            if not _free(w, n, e, r, roads):
                continue
            wall, roof = rng.uniform(3.0, 6.0), rng.uniform(1.5, 3.0)
            w.add("house", _box(n, e, sx, sy, wall))
            w.add("house", _roof(n, e, sx + 0.6, sy + 0.6, wall, roof), colour="roof")
            w.footprints.append(("house", n, e, r))
            counts["house"] += 1
    # Parked cars along the road edges.
    for _ in range(lay.cars * 4):
        if counts["car"] >= lay.cars:
            break
        n = float(rng.uniform(fence.x_min + 5.0, fence.x_max))
        side = rng.choice([-1.0, 1.0])
        e = float(side * (hw - 1.3))
        if any(math.hypot(n - fn, e - fe) < 6.0 for c, fn, fe, _ in w.footprints if c == "car"):
            continue
        if any(abs(n - x) < hw + 3.0 for x in lay.cross_roads_x):
            continue
        w.add("car", _box(n, e, 4.5, 1.8, 1.0, base=0.3))
        w.add("car", _box(n - 0.3, e, 2.4, 1.6, 0.5, base=1.3))
        w.footprints.append(("car", n, e, 2.4))
        counts["car"] += 1
    # Trees in the yards.
    for _ in range(lay.trees * 6):
        if counts["tree"] >= lay.trees:
            break
        n = float(rng.uniform(fence.x_min, fence.x_max))
        e = float(rng.uniform(fence.y_min, fence.y_max))
        crown = float(rng.uniform(1.5, 2.8))
        if not _free(w, n, e, crown, roads):
            continue
        trunk_h = float(rng.uniform(1.8, 3.5))
        w.add("tree", _cylinder(np.array([n, e, 0.0]), np.array([n, e, -trunk_h]), 0.2),
              colour="trunk")
        w.add("tree", _sphere(np.array([n, e, -(trunk_h + crown * 0.8)]), crown))
        w.footprints.append(("tree", n, e, crown))
        counts["tree"] += 1
    # Power poles along the south road edge, cables between neighbours (catenary sag).
    if lay.poles >= 2:
        e = -(hw + 1.5)
        xs = np.linspace(fence.x_min + 15.0, fence.x_max - 15.0, lay.poles)
        tops = []
        for x in xs:
            n = float(x)
            if any(abs(n - cx) < hw + 1.0 for cx in lay.cross_roads_x):
                n += 2.0 * hw
            h = 9.0
            w.add("pole", _cylinder(np.array([n, e, 0.0]), np.array([n, e, -h]), 0.15))
            w.footprints.append(("pole", n, e, 0.3))
            counts["pole"] += 1
            tops.append(np.array([n, e, -(h - 0.5)]))
        for a, b in zip(tops[:-1], tops[1:], strict=True):
            _cable(w, a, b, sag_m=0.8)
            counts["cable"] += 1


def _cable(w: World, a: np.ndarray, b: np.ndarray, sag_m: float, segments: int = 12) -> None:
    """A sagging cable from a to b as thin cylinders along a parabola (catenary to 1st order)."""
    pts = []
    for i in range(segments + 1):
        s = i / segments
        p = a + (b - a) * s
        p = p + np.array([0.0, 0.0, 4.0 * sag_m * s * (1.0 - s)])
        pts.append(p)
    mesh = o3d.geometry.TriangleMesh()
    for p, q in zip(pts[:-1], pts[1:], strict=True):
        mesh += _cylinder(p, q, 0.02, resolution=4)
    w.add("cable", mesh)


# -- the drone's own shape (used by the cameras to show other drones) ----------------------
def drone_mesh() -> list[tuple[str, o3d.geometry.TriangleMesh]]:
    """An F450 in its body frame (FRD): centre body, four arms, four rotor discs, gear."""
    parts: list[tuple[str, o3d.geometry.TriangleMesh]] = []
    parts.append(("drone", _box(0.0, 0.0, 0.14, 0.14, 0.06, base=-0.03)))
    arm = 0.225
    for k in range(4):
        ang = math.radians(45.0 + 90.0 * k)
        tip = np.array([arm * math.cos(ang), arm * math.sin(ang), 0.0])
        parts.append(("drone", _cylinder(np.zeros(3), tip, 0.012, resolution=6)))
        disc = o3d.geometry.TriangleMesh.create_cylinder(0.12, 0.01, resolution=12)
        disc.translate(tip + np.array([0.0, 0.0, -0.03]))
        parts.append(("rotor", disc))
    for s in (-1.0, 1.0):
        parts.append(("drone", _cylinder(np.array([0.0, s * 0.08, 0.0]),
                                         np.array([0.0, s * 0.1, 0.15]), 0.008, resolution=4)))
    return parts


DRONE_RADIUS_M = 0.35
"""Collision radius of an F450: half the 0.45 m motor-to-motor diagonal plus a 9.4 in
propeller's 0.12 m radius (0.345 m, as the drone mesh)."""
