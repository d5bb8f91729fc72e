"""Synthetic, auto-labelled drone images from the simulator's own renderer (thesis Chapter
III.4: 2,000 AirSim images labelled by projection).

Each sample is a camera pose in a scenario's world with zero, one or two F450s placed in
front of it at random ranges, bearings and attitudes; the RGB frame the environments'
camera renders and the tight boxes of the drones visible in it (``labels.visible_boxes``).
A dataset folder holds:

- ``images/NNNNNN.png``: the RGB frames (the scenario camera's size, 256 x 144 by default);
- ``labels/NNNNNN.txt``: one line ``0 cx cy w h`` per visible drone, normalised (the
  YOLO/darknet format, so darknet or ultralytics can train on the same folder);
- ``dataset.json``: the generating config, the counts and, per image, the pose, the drones'
  poses and each box's drone range from the camera's body centre (m), so that any sample can
  be rendered again (with the same renderer, ``COUNTERDRONE_RENDERER``).

A drone with fewer than ``labels.MIN_LABEL_PIXELS`` visible pixels gets no label (a speck the
detector is not asked to find); two drones of one image may overlap in view.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from detection.labels import Box, from_yolo, to_yolo, visible_boxes
from sim_bridge.camera import PinholeCamera
from sim_bridge.files import atomic_write_bytes
from sim_bridge.frames import Quat, quat_from_euler
from sim_bridge.world import World

FORMAT_VERSION = 1


@dataclass(frozen=True)
class DatasetConfig:
    """How a synthetic detection dataset is drawn."""

    images: int = 2000
    """Number of images (thesis: 2,000 simulator images)."""
    scenarios: tuple[str, ...] = ("thesis/ch6-model1", "thesis/ch5-case2.1")
    """Presets whose worlds (houses, trees, wires, cars) are the backgrounds."""
    worlds_per_scenario: int = 4
    """World layouts drawn per scenario (different seeds: different neighbourhoods)."""
    seed: int = 0
    """Seed of the worlds, poses and drones."""
    negative_fraction: float = 0.25
    """Share of images with no drone in view."""
    second_drone_fraction: float = 0.15
    """Share of the drone images with a second drone in view."""
    range_m: tuple[float, float] = (1.2, 20.0)
    """Range of a drone from the camera, m."""
    altitude_m: tuple[float, float] = (1.5, 12.0)
    """Camera (own drone) altitude, m."""
    tilt_deg: float = 12.0
    """Largest roll and pitch of the own drone and of the others, deg."""

    def __post_init__(self) -> None:
        if self.images < 1:
            raise ValueError("images must be at least 1")
        if not self.scenarios:
            raise ValueError("scenarios must name at least one preset")
        if self.worlds_per_scenario < 1:
            raise ValueError("worlds_per_scenario must be at least 1")
        for name in ("negative_fraction", "second_drone_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} {getattr(self, name)} outside [0, 1]")
        if len(self.range_m) != 2 or len(self.altitude_m) != 2:
            raise ValueError("range_m and altitude_m are (low, high) pairs")
        if not 0.0 <= self.tilt_deg <= 45.0:
            raise ValueError(f"tilt_deg {self.tilt_deg} outside [0, 45]")
        if self.worlds_per_scenario >= 100 or len(self.scenarios) > 10:
            raise ValueError("at most 10 scenarios and 99 worlds each (world seeds are "
                             "seed * 1000 + scenario * 100 + world)")
        lo, hi = self.range_m
        if not 0.5 <= lo < hi:
            raise ValueError(f"range_m {self.range_m}: need 0.5 <= low < high")
        lo, hi = self.altitude_m
        if not 0.5 <= lo < hi:
            raise ValueError(f"altitude_m {self.altitude_m}: need 0.5 <= low < high")


@dataclass
class Sample:
    """One rendered, labelled image."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    boxes: list[Box]
    """Visible drones' pixel boxes (u0, v0, u1, v1)."""
    ranges_m: list[float]
    """Each box's drone range from the camera, m."""
    meta: dict[str, Any]
    """Pose, world and drone placements: enough to render it again."""


def _random_quat(rng: np.random.Generator, tilt_rad: float, yaw: float | None = None) -> Quat:
    y = float(rng.uniform(-math.pi, math.pi)) if yaw is None else yaw
    return quat_from_euler(float(rng.uniform(-tilt_rad, tilt_rad)),
                           float(rng.uniform(-tilt_rad, tilt_rad)), y)


def _clear(world: World, point: np.ndarray, margin_m: float) -> bool:
    """The point is outside every obstacle and at least margin_m from its surface."""
    if world.obstacle_distance_lower_bound(point)[0] > margin_m:
        return True
    return (not bool(world.inside_obstacle(point)[0])
            and float(world.nearest_obstacle(point)[0][0]) > margin_m)


def _free_pose(world: World, rng: np.random.Generator, cfg: DatasetConfig
               ) -> tuple[float, float, float]:
    """A camera position inside the geofence, clear of every obstacle by 0.5 m."""
    g = world.geofence
    for _ in range(1000):
        p = (float(rng.uniform(g.x_min + 1.0, g.x_max - 1.0)),
             float(rng.uniform(g.y_min + 1.0, g.y_max - 1.0)),
             -float(rng.uniform(*cfg.altitude_m)))
        if _clear(world, np.array([p]), 0.5):
            return p
    raise RuntimeError("no free camera position in 1000 tries: is the world all obstacles?")


def _drone_in_view(world: World, camera: PinholeCamera, pos: tuple[float, float, float],
                   q: Quat, rng: np.random.Generator, cfg: DatasetConfig
                   ) -> tuple[float, float, float] | None:
    """A drone position whose centre projects into the image at a random pixel and range,
    clear of obstacles and above the ground; None when ten draws found none."""
    c = camera.config
    for _ in range(10):
        u, v = rng.uniform(0, c.width), rng.uniform(0, c.height)
        rng_m = float(rng.uniform(*cfg.range_m))
        p = camera.unproject(u, v, rng_m, pos, q)
        if p[2] > -0.5:  # below 0.5 m altitude
            continue
        if _clear(world, p[None, :], 0.4):
            return (float(p[0]), float(p[1]), float(p[2]))
    return None


def _draw(world: World, world_key: str, camera: PinholeCamera, rng: np.random.Generator,
          cfg: DatasetConfig) -> Sample:
    pos = _free_pose(world, rng, cfg)
    q = _random_quat(rng, math.radians(cfg.tilt_deg))
    tilt = math.radians(cfg.tilt_deg)
    drones: list[tuple[tuple[float, float, float], Quat]] = []
    if rng.uniform() >= cfg.negative_fraction:
        n = 2 if rng.uniform() < cfg.second_drone_fraction else 1
        for _ in range(n):
            d = _drone_in_view(world, camera, pos, q, rng, cfg)
            if d is not None:
                drones.append((d, _random_quat(rng, tilt)))
    frame = camera.render(world, pos, q, drones=drones, rgb=True)
    assert frame.rgb is not None
    seen = [(b, math.dist(d, pos)) for b, (d, _) in
            zip(visible_boxes(frame.drone_index, len(drones)), drones, strict=True)
            if b is not None]
    meta = {"world": world_key, "position_ned": list(pos), "quaternion": list(q),
            "drones": [{"position_ned": list(d), "quaternion": list(dq),
                        "range_m": math.dist(d, pos)} for d, dq in drones]}
    return Sample(frame.rgb, [b for b, _ in seen], [r for _, r in seen], meta)


def resolve_scenario(name: str) -> Any:
    """The preset (or .toml file) of a dataset's background world."""
    from scenarios.presets import resolve  # presets are data shipped with the package

    return resolve(name)


def _worlds(cfg: DatasetConfig) -> Iterator[tuple[str, World, PinholeCamera]]:
    for s_idx, name in enumerate(cfg.scenarios):
        sc = resolve_scenario(name)
        camera = PinholeCamera(sc.camera)
        for k in range(cfg.worlds_per_scenario):
            seed = cfg.seed * 1000 + s_idx * 100 + k
            yield f"{name}#{seed}", sc.build_world(seed), camera


def generate(cfg: DatasetConfig) -> Iterator[Sample]:
    """The dataset's samples in order, the images spread evenly over the worlds."""
    rng = np.random.default_rng(cfg.seed)
    worlds = list(_worlds(cfg))
    for i in range(cfg.images):
        key, world, camera = worlds[i * len(worlds) // cfg.images]
        yield _draw(world, key, camera, rng, cfg)


def write_dataset(out: str | Path, cfg: DatasetConfig) -> dict[str, Any]:
    """Render and write a dataset folder; returns its summary (also ``dataset.json``).
    Refuses a folder that already holds a dataset."""
    root = Path(out)
    if (root / "dataset.json").exists():
        raise FileExistsError(f"{root} already holds a dataset (dataset.json)")
    for sub in ("images", "labels"):
        if (root / sub).is_dir() and any((root / sub).iterdir()):
            raise FileExistsError(f"{root / sub} is not empty (an interrupted earlier run?): "
                                  "a darknet-style reader would mix its files in")
    cameras = {resolve_scenario(name).camera for name in cfg.scenarios}  # fail before writing
    if len(cameras) != 1:
        raise ValueError(f"the scenarios {cfg.scenarios} have different cameras: one image "
                         "size per dataset")
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "labels").mkdir(parents=True, exist_ok=True)
    items = []
    counts = {"images": 0, "with_drone": 0, "boxes": 0}
    for i, s in enumerate(generate(cfg)):
        stem = f"{i:06d}"
        ok, png = cv2.imencode(".png", cv2.cvtColor(s.rgb, cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"PNG encoding of image {i} failed")
        atomic_write_bytes(root / "images" / f"{stem}.png", png.tobytes())
        h, w = s.rgb.shape[:2]
        lines = "".join("0 {:.6f} {:.6f} {:.6f} {:.6f}\n".format(*to_yolo(b, w, h))
                        for b in s.boxes)
        atomic_write_bytes(root / "labels" / f"{stem}.txt", lines.encode())
        counts["images"] += 1
        counts["with_drone"] += bool(s.boxes)
        counts["boxes"] += len(s.boxes)
        items.append(dict(s.meta, image=f"images/{stem}.png", boxes=[list(b) for b in s.boxes],
                          box_ranges_m=s.ranges_m))
    summary = {"format": FORMAT_VERSION, "config": dataclasses.asdict(cfg), "counts": counts,
               "items": items}
    atomic_write_bytes(root / "dataset.json", json.dumps(summary, indent=1).encode())
    return summary


@dataclass
class LoadedDataset:
    """A dataset folder in memory."""

    images: np.ndarray
    """(N, H, W, 3) uint8 RGB."""
    boxes: list[list[Box]]
    """Pixel boxes per image."""
    ranges_m: list[list[float]]
    """Range of each box's drone from the camera, m."""
    root: Path


def load_dataset(root: str | Path) -> LoadedDataset:
    """Images and labels of a dataset folder (``dataset.json`` lists the images)."""
    root = Path(root)
    index = root / "dataset.json"
    if not index.is_file():
        raise FileNotFoundError(f"{root} is not a dataset folder (no dataset.json)")
    meta = json.loads(index.read_text())
    if meta.get("format") != FORMAT_VERSION or not isinstance(meta.get("items"), list):
        raise ValueError(f"{index}: not a format-{FORMAT_VERSION} dataset index (format "
                         f"{meta.get('format')!r}, items list {'items' in meta})")
    images: list[np.ndarray] = []
    boxes: list[list[Box]] = []
    ranges: list[list[float]] = []
    for item in meta["items"]:
        path = root / item["image"]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{path}: not a readable image")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        label = (root / "labels" / (path.stem + ".txt")).read_text().split("\n")
        bs = []
        for n, line in enumerate(label, 1):
            if not line.strip():
                continue
            parts = line.split()
            if len(parts) != 5 or parts[0] != "0":
                raise ValueError(f"{path.stem}.txt line {n}: expected '0 cx cy w h', got "
                                 f"{line!r}")
            cx, cy, bw, bh = (float(x) for x in parts[1:])
            box = from_yolo(cx, cy, bw, bh, w, h)
            if not (0.0 <= cx <= 1.0 and 0.0 <= cy <= 1.0 and bw > 0.0 and bh > 0.0
                    and box[2] > box[0] and box[3] > box[1]):
                raise ValueError(f"{path.stem}.txt line {n}: box {line!r} is empty or its "
                                 "centre is outside the image")
            bs.append(box)
        rs = [float(r) for r in item.get("box_ranges_m", [])]
        if len(rs) != len(bs):
            raise ValueError(f"{path.stem}: {len(bs)} labels but {len(rs)} ranges in "
                             f"dataset.json")
        if images and rgb.shape != images[0].shape:
            raise ValueError(f"{path}: {rgb.shape[1]}x{rgb.shape[0]}, but the first image is "
                             f"{images[0].shape[1]}x{images[0].shape[0]}: one size per dataset")
        images.append(rgb)
        boxes.append(bs)
        ranges.append(rs)
    if not images:
        raise ValueError(f"{root}: the dataset has no images")
    return LoadedDataset(np.stack(images), boxes, ranges, root)
