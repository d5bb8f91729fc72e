"""Run folders and checkpoint files: atomic writes (temp file + rename) and lookup.

A run folder ``runs/NAME/`` holds ``config.json``, ``metrics.csv``, ``rewards.csv``,
``evaluations.csv`` and ``checkpoints/`` with ``last.pt``, the replay memory saved with it
(``replay-STEP.npz``, named in ``last.pt``; written before ``last.pt`` and the older one removed
after, so a kill at any point leaves a ``last.pt`` whose replay file exists) and ``best.pt``
(best periodic greedy evaluation). A checkpoint is a torch file of plain types:
``agent`` (DQNAgent.state_dict), ``image_shape``, ``n_scalars``, ``n_actions``, ``config`` (the
effective TrainConfig as a dict), ``requested`` (the config as given, for resume checks) and
``loop`` (counters, rng state, evaluations).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from sim_bridge.files import atomic_open, atomic_write_bytes, atomic_write_text

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "save_checkpoint",
           "load_checkpoint", "resolve_checkpoint", "replay_name", "eval_checkpoint_name"]

CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
BEST = "best.pt"
REPLAY_GLOB = "replay-*.npz"


def replay_name(step: int) -> str:
    """File name of the replay memory saved with the last checkpoint at ``step``."""
    return f"replay-{step:09d}.npz"


def eval_checkpoint_name(step: int) -> str:
    """File name of the checkpoint kept at the evaluation of ``step`` (keep_eval_checkpoints)."""
    return f"eval-{step:09d}.pt"


def atomic_write_json(path: Path, obj: Any) -> None:
    """Pretty JSON, atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """torch.save ``payload`` to ``path`` atomically."""
    with atomic_open(path) as fh:
        torch.save(payload, fh)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint written by ``save_checkpoint`` (plain types only, weights_only)."""
    payload: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
    return payload


def resolve_checkpoint(source: str | os.PathLike[str], which: str = "best") -> Path:
    """A checkpoint file from a file path or a run folder (``best``, falling back to ``last``)."""
    p = Path(source)
    if p.is_file():
        return p
    folder = p / CHECKPOINT_DIR
    if not folder.is_dir():
        raise FileNotFoundError(f"{source}: neither a checkpoint file nor a run folder")
    order = [BEST, LAST] if which == "best" else [LAST, BEST]
    for name in order:
        if (folder / name).is_file():
            return folder / name
    raise FileNotFoundError(f"{source}: no checkpoint in {folder}")


def replay_file(run: str | os.PathLike[str]) -> Path:
    """The replay memory saved with a run folder's last checkpoint (or an .npz path itself)."""
    p = Path(run)
    if p.suffix == ".npz":
        path = p
    else:
        last = p / CHECKPOINT_DIR / LAST
        if not last.is_file():
            raise FileNotFoundError(f"{run}: no last checkpoint at {last}")
        name = load_checkpoint(last)["loop"].get("replay")
        if name is None:
            raise FileNotFoundError(f"{run}: the last checkpoint was saved without its replay")
        path = p / CHECKPOINT_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"{run}: no saved replay memory at {path}")
    return path
