"""A single-class grid detector (YOLO-style, one box per cell) small enough to run in the
environments' step on one CPU core, and the ``DroneDetector`` that wraps a trained one.

The thesis' detectors are YOLO-v3 variants (Drone-Net's 24 layers up to EfficientNet-B0's
145) run on a GPU. Ours sees only simulator images of one drone model, so it is far smaller:
seven 3 x 3 convolutions (two dilated for context), stride 8, and a 1 x 1 head predicting per
cell an objectness logit, the box centre's offset in the cell and its log size relative to an
8 px anchor.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from detection.labels import Box
from detection.metrics import Detection, iou
from sim_bridge.files import atomic_open


def _single_thread_after_fork() -> None:
    # A process forked after torch ran an OpenMP parallel region (gymnasium's AsyncVectorEnv
    # forks its workers) hangs in its next parallel region (libgomp does not survive fork);
    # one intra-op thread runs inline, without the pool. Env workers want one thread anyway.
    torch.set_num_threads(1)


os.register_at_fork(after_in_child=_single_thread_after_fork)

STRIDE = 8
"""Pixels per grid cell."""
ANCHOR_PX = 8.0
"""Box size a zero size output means, px."""
CHECKPOINT_FORMAT = 1
PRETRAINED = Path(__file__).resolve().parent / "pretrained" / "drone-detector.pt"
"""The shipped detector (trained by ``counterdrone detector train``; see docs/results.md)."""


def _block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout), nn.LeakyReLU(0.1, inplace=True))


class GridDetector(nn.Module):
    """(B, 3, H, W) float in [0, 1] -> (B, 5, H/8, W/8): objectness logit, x and y offset
    logits, log width and log height over ANCHOR_PX. H and W must be multiples of 8."""

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        if width < 4:
            raise ValueError(f"width {width} < 4")
        w = width
        self.width = width
        self.features = nn.Sequential(
            _block(3, w, stride=2),
            _block(w, 3 * w // 2, stride=2),
            _block(3 * w // 2, 3 * w // 2),
            _block(3 * w // 2, 3 * w, stride=2),
            _block(3 * w, 3 * w, dilation=2),
            _block(3 * w, 3 * w, dilation=4),
            _block(3 * w, 3 * w))
        self.head = nn.Conv2d(3 * w, 5, 1)
        # Start with every cell giving P(drone) = 1 %: the focal loss' prior.
        bias = self.head.bias
        assert bias is not None
        with torch.no_grad():
            bias.zero_()
            bias[0] = -math.log(99.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def encode_targets(boxes: Sequence[Sequence[Box]], grid_hw: tuple[int, int]
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-cell training targets of a batch: objectness (B, gh, gw) in {0, 1} and box
    (B, 4, gh, gw): x, y offset of the centre in its cell (0..1), log(w / anchor),
    log(h / anchor). Two boxes centred in one cell: the larger one is kept."""
    gh, gw = grid_hw
    obj = torch.zeros(len(boxes), gh, gw)
    box = torch.zeros(len(boxes), 4, gh, gw)
    area = np.zeros((len(boxes), gh, gw))
    for b, image_boxes in enumerate(boxes):
        for u0, v0, u1, v1 in image_boxes:
            w, h = u1 - u0, v1 - v0
            if w <= 0 or h <= 0:
                continue
            cx, cy = (u0 + u1) / 2.0 / STRIDE, (v0 + v1) / 2.0 / STRIDE
            j, i = min(int(cx), gw - 1), min(int(cy), gh - 1)
            if area[b, i, j] >= w * h:
                continue
            area[b, i, j] = w * h
            obj[b, i, j] = 1.0
            box[b, :, i, j] = torch.tensor([cx - j, cy - i, math.log(w / ANCHOR_PX),
                                            math.log(h / ANCHOR_PX)])
    return obj, box


def detection_loss(out: torch.Tensor, obj: torch.Tensor, box: torch.Tensor,
                   gamma: float = 2.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Focal objectness loss over all cells plus centre (BCE) and size (smooth L1) losses
    over the cells holding a box, each normalised by the number of boxes. The focal weight
    alpha is 0.75 on the cells holding a box and 0.25 on the others (RetinaNet's 0.25 is on
    its positives; here one cell per drone is positive among 576, so they get the weight)."""
    logit = out[:, 0]
    n_pos = obj.sum().clamp(min=1.0)
    p = torch.sigmoid(logit)
    ce = F.binary_cross_entropy_with_logits(logit, obj, reduction="none")
    p_t = p * obj + (1.0 - p) * (1.0 - obj)
    alpha = 0.75 * obj + 0.25 * (1.0 - obj)
    l_obj = (alpha * (1.0 - p_t) ** gamma * ce).sum() / n_pos
    pos = obj > 0.5
    if pos.any():
        pred = out[:, 1:].permute(0, 2, 3, 1)[pos]
        tgt = box.permute(0, 2, 3, 1)[pos]
        l_xy = F.binary_cross_entropy_with_logits(pred[:, :2], tgt[:, :2], reduction="sum")
        l_wh = F.smooth_l1_loss(pred[:, 2:], tgt[:, 2:], reduction="sum", beta=0.1)
        l_box = (l_xy + l_wh) / n_pos
    else:
        l_box = out.sum() * 0.0
    loss = l_obj + l_box
    return loss, {"loss": float(loss.detach()), "objectness": float(l_obj.detach()),
                  "box": float(l_box.detach())}


def nms(dets: list[Detection], iou_threshold: float = 0.45) -> list[Detection]:
    """Greedy non-maximum suppression, highest score first."""
    kept: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d[1]):
        if all(iou(d[0], k[0]) < iou_threshold for k in kept):
            kept.append(d)
    return kept


def decode(out: torch.Tensor, image_hw: tuple[int, int], min_score: float,
           max_candidates: int = 50) -> list[list[Detection]]:
    """Boxes scoring at least min_score per image (at most max_candidates cells, best
    first), clipped to image_hw, after NMS."""
    h, w = image_hw
    b_n, _, gh, gw = out.shape
    score = torch.sigmoid(out[:, 0]).reshape(b_n, -1).numpy()
    xy = torch.sigmoid(out[:, 1:3]).reshape(b_n, 2, -1).numpy()
    wh = (np.exp(np.clip(out[:, 3:5].numpy(), -6.0, 6.0)) * ANCHOR_PX).reshape(b_n, 2, -1)
    result: list[list[Detection]] = []
    for b in range(b_n):
        cand = np.nonzero(score[b] >= min_score)[0]
        if len(cand) > max_candidates:
            cand = cand[np.argsort(-score[b, cand], kind="stable")[:max_candidates]]
        i, j = np.divmod(cand, gw)
        cx = (j + xy[b, 0, cand]) * STRIDE
        cy = (i + xy[b, 1, cand]) * STRIDE
        half_w, half_h = wh[b, 0, cand] / 2.0, wh[b, 1, cand] / 2.0
        u0 = np.clip(np.round(cx - half_w), 0, w).astype(int)
        v0 = np.clip(np.round(cy - half_h), 0, h).astype(int)
        u1 = np.clip(np.round(cx + half_w), 0, w).astype(int)
        v1 = np.clip(np.round(cy + half_h), 0, h).astype(int)
        dets: list[Detection] = [
            ((int(u0[k]), int(v0[k]), int(u1[k]), int(v1[k])), float(score[b, c]))
            for k, c in enumerate(cand) if u1[k] > u0[k] and v1[k] > v0[k]]
        result.append(nms(dets))
    return result


def to_input(images: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H', W') float in [0, 1], padded (zeros, bottom and
    right) to multiples of the stride."""
    if images.ndim != 4 or images.shape[3] != 3 or images.dtype != np.uint8:
        raise ValueError(f"expected (N, H, W, 3) uint8 images, got {images.shape} "
                         f"{images.dtype}")
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
    h, w = images.shape[1:3]
    ph, pw = -h % STRIDE, -w % STRIDE
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph))
    return x


class DroneDetector:
    """A trained GridDetector in eval mode: RGB images in, scored pixel boxes out."""

    def __init__(self, net: GridDetector, score_threshold: float = 0.5,
                 info: dict[str, Any] | None = None) -> None:
        self.net = net.eval()
        self.score_threshold = score_threshold
        self.info = info or {}
        """What the checkpoint says of itself: training config, validation metrics."""

    @torch.no_grad()
    def detect_batch(self, images: np.ndarray, min_score: float | None = None
                     ) -> list[list[Detection]]:
        """Detections (box, score), best first, of each (H, W, 3) uint8 RGB image."""
        thr = self.score_threshold if min_score is None else min_score
        out = self.net(to_input(images))
        return decode(out, images.shape[1:3], thr)

    def detect(self, rgb: np.ndarray, min_score: float | None = None) -> list[Detection]:
        """Detections of one (H, W, 3) uint8 RGB image, best first."""
        return self.detect_batch(rgb[None], min_score)[0]

    def best_box(self, rgb: np.ndarray) -> Box | None:
        """The highest-scoring box above the threshold, or None: what the environments paint."""
        dets = self.detect(rgb)
        return dets[0][0] if dets else None

    def save(self, path: str | Path) -> None:
        """Checkpoint with the weights and ``info`` (written atomically)."""
        with atomic_open(path) as fh:
            torch.save({"format": CHECKPOINT_FORMAT, "width": self.net.width,
                        "score_threshold": self.score_threshold, "info": self.info,
                        "state_dict": self.net.state_dict()}, fh)


def load_detector(path: str | Path | None = None) -> DroneDetector:
    """A saved detector; None: the shipped one (``detection/pretrained/drone-detector.pt``)."""
    p = Path(path) if path else PRETRAINED
    if not p.is_file():
        raise FileNotFoundError(f"no detector checkpoint at {p}")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a file that is not its own
        raise ValueError(f"{p}: not a detector checkpoint (unreadable: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{p}: not a detector checkpoint (format {CHECKPOINT_FORMAT})")
    try:
        net = GridDetector(int(data["width"]))
        net.load_state_dict(data["state_dict"])
        return DroneDetector(net, float(data["score_threshold"]), dict(data.get("info", {})))
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ValueError(f"{p}: not a detector checkpoint ({type(exc).__name__}: {exc})"
                         ) from None


_SHARED: dict[str, DroneDetector] = {}


def shared_detector(path: str | Path | None = None) -> DroneDetector:
    """One loaded detector per checkpoint path for the whole process (environments and
    demonstration converters use it read-only; ``load_detector`` gives a private copy)."""
    key = str(Path(path).resolve()) if path else str(PRETRAINED)
    det = _SHARED.get(key)
    if det is None:
        det = _SHARED[key] = load_detector(path)
    return det
