"""Policy exports: a checkpoint reduced to what acting needs (the online network), for
shipping (``agents/pretrained/``). The training state (target network, optimizer, replay) is
dropped; weights are stored in half precision, and with ``quantize`` the large matrices (the
JNN's first dense layer holds 98 % of Model-1's weights) as int8 with one scale per output
row (symmetric), dequantized on load. ``tests`` check the greedy actions survive.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from agents.checkpoint import load_checkpoint, resolve_checkpoint, save_checkpoint

_INT8 = torch.int8


QUANTIZE_MIN_ELEMENTS = 1_000_000
"""Matrices at least this large are stored as int8 by ``quantize``."""


def export_policy(source: str | Path, out: str | Path, half: bool = True,
                  quantize: bool = False, evaluation: dict[str, Any] | None = None) -> Path:
    """Write the policy of ``source`` (checkpoint or run folder, best first) to ``out``."""
    payload = load_checkpoint(resolve_checkpoint(source))
    q = dict(payload["agent"]["q"])
    q_int8, q_scale = {}, {}
    if quantize:
        for k, v in list(q.items()):
            if v.is_floating_point() and v.dim() == 2 and v.numel() >= QUANTIZE_MIN_ELEMENTS:
                scale = v.abs().amax(dim=1).clamp_min(1e-12) / 127.0
                q_int8[k] = (v / scale[:, None]).round().clamp(-127, 127).to(dtype=_INT8)
                q_scale[k] = scale.float()
                del q[k]
    if half:
        q = {k: v.half() if v.is_floating_point() else v for k, v in q.items()}
    slim = {k: v for k, v in payload.items() if k not in ("agent", "loop")}
    slim["agent"] = {"q": q, "q_int8": q_int8, "q_scale": q_scale, "target": None,
                     "optimizer": None, "gradient_steps": payload["agent"]["gradient_steps"],
                     "frozen": []}
    slim["exported_from"] = str(source)
    slim["trained_steps"] = int(payload.get("loop", {}).get("step", 0))
    if evaluation is not None:
        slim["evaluation"] = evaluation
    path = Path(out)
    save_checkpoint(path, slim)
    return path


def policy_size_bytes(path: str | Path) -> int:
    return Path(path).stat().st_size

