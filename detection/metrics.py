"""Detection metrics of thesis Appendix A: TP, TN, FP, FN, accuracy, precision, recall, F1
(Table A-3) and mAP@0.5 (Table A-2; one class, so the AP of "drone").

Counting: a detection matches an unmatched ground-truth box of its image when their IoU is at
least ``iou_threshold`` (greedy, highest score first). Matched detections are TP, unmatched
detections FP, unmatched ground truths FN, and an image with neither a drone nor a detection
is one TN. Accuracy = (TP + TN) / (TP + TN + FP + FN), as the thesis' table adds them up.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from detection.labels import Box

Detection = tuple[Box, float]
"""A pixel box and its score in [0, 1]."""


def iou(a: Box, b: Box) -> float:
    """Intersection over union of two pixel boxes (0 when either is empty)."""
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _check_iou_threshold(iou_threshold: float) -> None:
    if not 0.0 < iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold {iou_threshold} outside (0, 1]")


def _match_index(dets: Sequence[Detection], gts: Sequence[Box], iou_threshold: float
                 ) -> list[int]:
    """Per detection (in the given order), the index of the ground truth it matched or -1."""
    used = [False] * len(gts)
    matched = []
    for box, _ in dets:
        best, best_j = iou_threshold, -1
        for j, g in enumerate(gts):
            if not used[j]:
                v = iou(box, g)
                if v >= best:
                    best, best_j = v, j
        if best_j >= 0:
            used[best_j] = True
        matched.append(best_j)
    return matched


def _match(dets: Sequence[Detection], gts: Sequence[Box], iou_threshold: float
           ) -> list[bool]:
    """Per detection (in the given order), whether it matched a ground truth."""
    return [j >= 0 for j in _match_index(dets, gts, iou_threshold)]


def average_precision(detections: Sequence[Sequence[Detection]],
                      ground_truth: Sequence[Sequence[Box]], iou_threshold: float = 0.5
                      ) -> float:
    """AP of all detections over the images: the area under the precision-recall curve with
    precision made monotone (VOC 2010+ all-point interpolation). 0 with no ground truth."""
    _check_iou_threshold(iou_threshold)
    n_gt = sum(len(g) for g in ground_truth)
    if n_gt == 0:
        return 0.0
    scored: list[tuple[float, bool]] = []
    for dets, gts in zip(detections, ground_truth, strict=True):
        order = sorted(dets, key=lambda d: -d[1])
        scored.extend(zip((s for _, s in order), _match(order, gts, iou_threshold),
                          strict=True))
    if not scored:
        return 0.0
    scored.sort(key=lambda x: -x[0])
    hits = np.array([h for _, h in scored], float)
    tp = np.cumsum(hits)
    fp = np.cumsum(1.0 - hits)
    recall = np.concatenate([[0.0], tp / n_gt])
    precision = np.concatenate([[1.0], tp / (tp + fp)])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum((recall[1:] - recall[:-1]) * precision[1:]))


def _counts(detections: Sequence[Sequence[Detection]], ground_truth: Sequence[Sequence[Box]],
            score_threshold: float, iou_threshold: float) -> tuple[int, int, int, int]:
    """TP, FP, FN, TN of the detections scoring at least score_threshold."""
    tp = fp = fn = tn = 0
    for dets, gts in zip(detections, ground_truth, strict=True):
        kept = sorted((d for d in dets if d[1] >= score_threshold), key=lambda d: -d[1])
        hits = _match(kept, gts, iou_threshold)
        tp += sum(hits)
        fp += len(hits) - sum(hits)
        fn += len(gts) - sum(hits)
        tn += not gts and not kept
    return tp, fp, fn, tn


def _f1(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return precision, recall, f1


def f1_score(detections: Sequence[Sequence[Detection]], ground_truth: Sequence[Sequence[Box]],
             score_threshold: float = 0.5, iou_threshold: float = 0.5) -> float:
    """F1 of the detections scoring at least score_threshold (``detection_counts``' f1,
    without computing the rest)."""
    tp, fp, fn, _ = _counts(detections, ground_truth, score_threshold, iou_threshold)
    return _f1(tp, fp, fn)[2]


def detection_counts(detections: Sequence[Sequence[Detection]],
                     ground_truth: Sequence[Sequence[Box]], score_threshold: float = 0.5,
                     iou_threshold: float = 0.5) -> dict[str, Any]:
    """Table A-3's counts and rates for the detections scoring at least score_threshold,
    plus ``map50`` over all detections."""
    if len(detections) != len(ground_truth):
        raise ValueError(f"{len(detections)} detection lists for {len(ground_truth)} images")
    _check_iou_threshold(iou_threshold)
    tp, fp, fn, tn = _counts(detections, ground_truth, score_threshold, iou_threshold)
    total = tp + tn + fp + fn
    precision, recall, f1 = _f1(tp, fp, fn)
    return {"images": len(ground_truth), "TP": tp, "TN": tn, "FP": fp, "FN": fn,
            "accuracy": (tp + tn) / total if total else 0.0, "precision": precision,
            "recall": recall, "f1": f1,
            "map50": average_precision(detections, ground_truth, iou_threshold),
            "score_threshold": score_threshold, "iou_threshold": iou_threshold}


def recall_by_range(detections: Sequence[Sequence[Detection]],
                    ground_truth: Sequence[Sequence[Box]], ranges_m: Sequence[Sequence[float]],
                    edges_m: Sequence[float], score_threshold: float = 0.5,
                    iou_threshold: float = 0.5) -> list[dict[str, Any]]:
    """Recall of the drones whose range falls in each [edges[k], edges[k+1]) bin."""
    _check_iou_threshold(iou_threshold)
    if len(edges_m) < 2 or any(b <= a for a, b in zip(edges_m, edges_m[1:], strict=False)):
        raise ValueError(f"range edges {tuple(edges_m)} must be two or more, increasing")
    found = np.zeros(len(edges_m) - 1, int)
    total = np.zeros(len(edges_m) - 1, int)
    for dets, gts, rs in zip(detections, ground_truth, ranges_m, strict=True):
        if len(rs) != len(gts):
            raise ValueError(f"{len(rs)} ranges for {len(gts)} boxes of one image")
        kept = sorted((d for d in dets if d[1] >= score_threshold), key=lambda d: -d[1])
        used = set(_match_index(kept, gts, iou_threshold))
        for j, r in enumerate(rs):
            k = int(np.searchsorted(edges_m, r, side="right")) - 1
            if 0 <= k < len(total):
                total[k] += 1
                found[k] += j in used
    return [{"range_m": [float(edges_m[k]), float(edges_m[k + 1])], "drones": int(total[k]),
             "recall": float(found[k] / total[k]) if total[k] else None}
            for k in range(len(total))]
