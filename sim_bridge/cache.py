"""The per-user folder for files the project derives on first use (lean F450, compiled loop)."""

from __future__ import annotations

import os
import tempfile


def cache_dir() -> str:
    """``$XDG_CACHE_HOME`` or ``~/.cache``, made if missing; the system temp folder where
    neither can be written."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    try:
        os.makedirs(base, exist_ok=True)
        if os.access(base, os.W_OK):
            return base
    except OSError:
        pass
    return tempfile.gettempdir()
