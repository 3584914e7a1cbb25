"""Work counted instead of time: a test pins how much a call does (Python function calls made), which
is the same on an idle machine and a loaded one, where a wall-clock limit is not."""

from __future__ import annotations

import sys
from typing import Any, Callable


def calls(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[Any, int]:
    """``fn(*args, **kwargs)`` and the number of function calls it made, Python's and C's (each a
    profiler ``call`` or ``c_call`` event): deterministic for deterministic code."""
    count = 0

    def profile(frame: Any, event: str, arg: Any) -> None:
        nonlocal count
        if event == "call" or event == "c_call":
            count += 1

    previous = sys.getprofile()
    sys.setprofile(profile)
    try:
        result = fn(*args, **kwargs)
    finally:
        sys.setprofile(previous)
    return result, count
