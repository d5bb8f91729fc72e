"""Training and evaluation of the drone detector on dataset folders (``detection.dataset``).

The thesis trained its YOLO-v3 models for 6,000 iterations and kept the weights of the best
mAP@0.5 (Appendix A.2); so does this: after every epoch the detector is scored on the
validation folder and the best one is saved.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from detection.dataset import LoadedDataset, load_dataset
from detection.labels import Box
from detection.metrics import Detection, detection_counts, f1_score, recall_by_range
from detection.model import (
    STRIDE,
    DroneDetector,
    GridDetector,
    detection_loss,
    encode_targets,
    to_input,
)
from sim_bridge.files import atomic_open, atomic_write_text

RANGE_BINS_M = (0.0, 5.0, 10.0, 15.0, 20.0, 1000.0)
"""Range bins of the evaluation's recall breakdown, m."""


@dataclass(frozen=True)
class DetectorTrainConfig:
    """Settings of a detector training run."""

    epochs: int = 25
    """Passes over the training images."""
    batch_size: int = 32
    """Images per gradient step."""
    lr: float = 2e-3
    """Adam learning rate (cosine-decayed to 5 % over the run)."""
    weight_decay: float = 1e-4
    """Adam weight decay."""
    width: int = 16
    """Channels of the first layer (the network's width)."""
    seed: int = 0
    """Seed of the initial weights, the shuffling and the augmentation."""
    score_threshold: float | None = None
    """Score a detection needs to count (saved with the detector); None: the one of the
    best F1 on the validation folder, chosen among 0.05, 0.10, ..., 0.95 after each epoch."""
    flip: bool = True
    """Augment with left-right flips."""
    brightness: float = 0.15
    """Augment with a random brightness scale in [1 - b, 1 + b]."""
    torch_threads: int = 0
    """torch CPU threads (0: leave torch's default)."""

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be at least 1")
        if self.score_threshold is not None and not 0.0 < self.score_threshold < 1.0:
            raise ValueError(f"score_threshold {self.score_threshold} outside (0, 1)")


def _augment(images: np.ndarray, boxes: list[list[Box]], rng: np.random.Generator,
             cfg: DetectorTrainConfig) -> tuple[np.ndarray, list[list[Box]]]:
    out = images.copy()
    w = images.shape[2]
    new_boxes = []
    for k in range(len(out)):
        bs = list(boxes[k])
        if cfg.flip and rng.uniform() < 0.5:
            out[k] = out[k, :, ::-1]
            bs = [(w - u1, v0, w - u0, v1) for u0, v0, u1, v1 in bs]
        if cfg.brightness > 0.0:
            s = rng.uniform(1.0 - cfg.brightness, 1.0 + cfg.brightness)
            out[k] = np.clip(out[k].astype(np.float32) * s, 0, 255).astype(np.uint8)
        new_boxes.append(bs)
    return out, new_boxes


def _detections(detector: DroneDetector, data: LoadedDataset, batch_size: int
                ) -> tuple[list[list[Detection]], float]:
    """Every detection scoring >= 0.01 per image, and the mean time per image, ms."""
    dets: list[list[Detection]] = []
    t0 = time.perf_counter()
    for i in range(0, len(data.images), batch_size):
        dets.extend(detector.detect_batch(data.images[i:i + batch_size], min_score=0.01))
    return dets, (time.perf_counter() - t0) / len(data.images) * 1e3


def best_f1_threshold(dets: list[list[Detection]], boxes: list[list[Box]],
                      iou_threshold: float = 0.5) -> float:
    """The score threshold among 0.05, 0.10, ..., 0.95 with the highest F1 (the lowest of
    equal ones)."""
    grid = [round(0.05 * k, 2) for k in range(1, 20)]
    f1 = [f1_score(dets, boxes, t, iou_threshold) for t in grid]
    return grid[int(np.argmax(f1))]


def evaluate_detector(detector: DroneDetector, data: LoadedDataset, batch_size: int = 64,
                      iou_threshold: float = 0.5) -> dict[str, Any]:
    """Table A-3's counts and rates and mAP@0.5 of the detector on a dataset, plus the mean
    inference time per image on this machine."""
    dets, per_image_ms = _detections(detector, data, batch_size)
    return _scores(dets, data, detector.score_threshold, iou_threshold, per_image_ms)


def _scores(dets: list[list[Detection]], data: LoadedDataset, score_threshold: float,
            iou_threshold: float, per_image_ms: float) -> dict[str, Any]:
    res = detection_counts(dets, data.boxes, score_threshold, iou_threshold)
    res["recall_by_range"] = recall_by_range(dets, data.boxes, data.ranges_m, RANGE_BINS_M,
                                             score_threshold, iou_threshold)
    res["ms_per_image_batched"] = per_image_ms
    return res


def train_detector(train_dir: str | Path, val_dir: str | Path, out: str | Path,
                   cfg: DetectorTrainConfig, log: Any = print) -> dict[str, Any]:
    """Train on one dataset folder, keep the best of the validation folder's mAP@0.5.

    Writes ``OUT/detector.pt`` (best), ``OUT/last.pt``, ``OUT/history.csv`` (one row per
    epoch) and ``OUT/summary.json``; returns the summary.
    """
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train = load_dataset(train_dir)
    val = load_dataset(val_dir)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = GridDetector(cfg.width)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = -(-len(train.images) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=cfg.epochs * steps_per_epoch, eta_min=cfg.lr * 0.05)
    h, w = train.images.shape[1:3]
    grid = (-(-h // STRIDE), -(-w // STRIDE))
    info_base = {"config": dataclasses.asdict(cfg), "train": str(train.root),
                 "validation": str(val.root), "image_hw": [h, w]}
    history: list[dict[str, Any]] = []
    best: dict[str, Any] | None = None
    t_start = time.perf_counter()
    for epoch in range(1, cfg.epochs + 1):
        net.train()
        order = rng.permutation(len(train.images))
        losses = []
        for s in range(steps_per_epoch):
            idx = order[s * cfg.batch_size:(s + 1) * cfg.batch_size]
            images, boxes = _augment(train.images[idx], [train.boxes[i] for i in idx], rng,
                                     cfg)
            obj, box = encode_targets(boxes, grid)
            loss, parts = detection_loss(net(to_input(images)), obj, box)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(parts["loss"])
        dets, per_image_ms = _detections(DroneDetector(net), val, 64)  # sets eval mode
        threshold = cfg.score_threshold
        if threshold is None:
            threshold = best_f1_threshold(dets, val.boxes)
        m = _scores(dets, val, threshold, 0.5, per_image_ms)
        row = {"epoch": epoch, "train_loss": float(np.mean(losses)), "score_threshold": threshold,
               "val_map50": m["map50"],
               "val_f1": m["f1"], "val_precision": m["precision"], "val_recall": m["recall"],
               "val_accuracy": m["accuracy"], "wall_time_s": time.perf_counter() - t_start}
        history.append(row)
        log(f"epoch {epoch}/{cfg.epochs}: loss {row['train_loss']:.4f}, validation mAP@0.5 "
            f"{m['map50']:.3f}, F1 {m['f1']:.3f} at score {threshold:.2f}, "
            f"{row['wall_time_s']:.0f} s")
        info = dict(info_base, epoch=epoch, validation_metrics=m)
        if best is None or m["map50"] > best["validation_metrics"]["map50"]:
            best = info
            DroneDetector(net, threshold, info).save(out / "detector.pt")
        DroneDetector(net, threshold, info).save(out / "last.pt")
        with atomic_open(out / "history.csv", "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(row))
            wr.writeheader()
            wr.writerows(history)
    assert best is not None
    summary = {"best_epoch": best["epoch"], "best_validation": best["validation_metrics"],
               "epochs": cfg.epochs, "train_images": len(train.images),
               "validation_images": len(val.images),
               "wall_time_s": time.perf_counter() - t_start, "config": dataclasses.asdict(cfg)}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary
