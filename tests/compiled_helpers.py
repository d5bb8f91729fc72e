"""The compiled inner loop in tests: skipped where this machine cannot build it, a failure in CI.

The equivalence tests (compiled against Python, to the bit) are what keeps ``inner_loop.c``
from drifting from the Python reference; a CI runner without a C compiler or the Python
headers would skip them all and pass. Where the ``CI`` environment variable is set (CI
services set ``CI=true``) a test that needs the compiled loop fails instead, saying why.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any, TypeVar

import pytest

from autopilot_emulator import compiled

F = TypeVar("F", bound=Callable[..., Any])


def in_ci() -> bool:
    """True where the ``CI`` environment variable is set to anything but empty, 0 or false."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require_compiled() -> None:
    """Skip the calling test where the compiled inner loop is unavailable; fail it in CI."""
    if compiled.available():
        return
    why = f"no compiled inner loop: {compiled.unavailable_reason()}"
    if in_ci():
        pytest.fail(f"{why}. CI is set, where the compiled path must be present: install a C "
                    f"compiler (cc, or $CC) and the Python headers", pytrace=False)
    pytest.skip(why)


def needs_compiler(test: F) -> F:
    """Decorator: the test runs ``require_compiled()`` first."""
    @functools.wraps(test)
    def run(*args: Any, **kwargs: Any) -> Any:
        require_compiled()
        return test(*args, **kwargs)
    return run  # type: ignore[return-value]
