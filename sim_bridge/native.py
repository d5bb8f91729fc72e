"""C extensions of the project built on first use (the compiled control loop, the raster).

Each is compiled with the system C compiler (``$CC``, else ``cc``) and the running Python's
headers into the user cache folder, named by a hash of its sources and headers, the flags and
the interpreter, built under a scratch name and renamed into place (parallel processes are
safe). Where that fails the caller gets the reason and falls back to its Python or open3d
path.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import warnings
from collections.abc import Callable, Sequence
from types import ModuleType

from sim_bridge.cache import cache_dir

CFLAGS = ("-O2", "-shared", "-fPIC", "-fno-fast-math", "-ffp-contract=off")
"""IEEE arithmetic: no -ffast-math, no contraction into FMA (results match to the bit)."""


def compiler() -> str | None:
    return shutil.which(os.environ.get("CC") or "cc")


def build(source: str | Sequence[str], stem: str, cflags: tuple[str, ...] = CFLAGS,
          headers: Sequence[str] = ()) -> str:
    """Path of the extension compiled from ``source`` (one C file, or several linked into one
    library), compiling it if these sources and ``headers`` (the files they include, which
    count in the cache key) have not been built yet; RuntimeError with the reason when it
    cannot be."""
    sources = (source,) if isinstance(source, str) else tuple(source)
    texts = []
    for name in (*sources, *headers):
        with open(name, "rb") as f:
            texts.append(f.read())
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler (set CC or install cc/gcc)")
    include = sysconfig.get_paths()["include"]
    if not os.path.isfile(os.path.join(include, "Python.h")):
        raise RuntimeError(f"no Python headers in {include} (install python3-dev)")
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    key = b"\0".join([*texts, " ".join(cflags).encode(), cc.encode(), sys.version.encode(),
                      include.encode()])
    digest = hashlib.sha256(key).hexdigest()[:16]
    path = os.path.join(cache_dir(), f"{stem}-{digest}{suffix}")
    if os.path.isfile(path):
        return path
    fd, scratch = tempfile.mkstemp(prefix=f"{stem}-", suffix=suffix, dir=os.path.dirname(path))
    os.close(fd)
    try:
        run = subprocess.run([cc, *cflags, f"-I{include}", "-o", scratch, *sources, "-lm"],
                             capture_output=True, text=True, timeout=120)
        if run.returncode != 0:
            raise RuntimeError(f"{cc} failed: {run.stderr.strip()[:500]}")
        os.replace(scratch, path)
    finally:
        if os.path.exists(scratch):
            os.unlink(scratch)
    return path


def import_extension(path: str, module_name: str) -> ModuleType:
    loader = importlib.machinery.ExtensionFileLoader(module_name, path)
    spec = importlib.util.spec_from_file_location(module_name, path, loader=loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def try_load(build: Callable[[], str], module_name: str) -> tuple[ModuleType | None, str | None]:
    """(module, None) once ``build()``'s library imports, else (None, why)."""
    try:
        return import_extension(build(), module_name), None
    except (OSError, ImportError, RuntimeError, subprocess.SubprocessError) as exc:
        return None, str(exc)


_warned: set[str] = set()
"""Backends whose fallback has been warned about (once per process each)."""


def choose_backend(choice: str, choices: tuple[str, str, str], argument: str, env_var: str,
                   available: Callable[[], bool], reason: Callable[[], str | None],
                   what: str, fallback_text: str) -> str:
    """Resolve ``choices`` = ("auto", compiled, fallback): ``auto`` (or ``env_var``'s value in
    its place) takes the compiled backend where it loads, else the fallback after one warning;
    naming the compiled one where it cannot load is an error with the reason."""
    auto, fast, slow = choices
    if choice not in choices:
        raise ValueError(f"{argument} must be one of {choices}, got {choice!r}")
    if choice == auto:
        choice = os.environ.get(env_var, auto) or auto
        if choice not in choices:
            raise ValueError(f"{env_var} must be one of {choices}, got {choice!r}")
    if choice == slow:
        return slow
    if available():
        return fast
    if choice == fast:
        raise RuntimeError(f"{what} unavailable: {reason()}")
    if what not in _warned:
        _warned.add(what)
        warnings.warn(f"{what} unavailable ({reason()}); {fallback_text}", RuntimeWarning,
                      stacklevel=4)
    return slow
