"""Memory checks before large allocations.

A size argument (an image resolution, a buffer size, a history length, a number of envs) is
checked against what it would cost *before* anything is built: :func:`check_memory` raises an
:class:`InsufficientMemoryError` that names the argument, the memory it would need, the memory
available and the largest value that fits, instead of a ``MemoryError`` from deep inside numpy
(or the machine swapping) half-way through a construction.

The budget is :data:`MEMORY_FRACTION` of the memory the operating system reports available
(``MemAvailable``, capped by a cgroup limit), or ``HIEM_MEMORY_LIMIT`` bytes when that
environment variable is set (``"512MiB"``, ``"2GB"`` and plain byte counts are accepted).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Mapping

#: Share of the available memory a single allocation may take; the rest is left to everything
#: else the process (and the machine) does.
MEMORY_FRACTION = 0.8
#: Environment variable that fixes the budget, in bytes (with an optional unit).
MEMORY_LIMIT_VARIABLE = "HIEM_MEMORY_LIMIT"

_UNITS = {
    "": 1,
    "b": 1,
    "k": 10**3,
    "kb": 10**3,
    "kib": 2**10,
    "m": 10**6,
    "mb": 10**6,
    "mib": 2**20,
    "g": 10**9,
    "gb": 10**9,
    "gib": 2**30,
    "t": 10**12,
    "tb": 10**12,
    "tib": 2**40,
}


class InsufficientMemoryError(ValueError, MemoryError):
    """A size argument whose allocation would not fit in memory.

    A ``ValueError`` (bad input, raised before any work) that ``except MemoryError`` catches too.
    """


def parse_bytes(text: str) -> int:
    """``"512MiB"`` -> 536870912; units b, k/kb, m/mb, g/gb, t/tb (powers of 1000) and kib, mib, gib, tib.

    :param text: a number of bytes with an optional unit
    """
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*([a-z]*)\s*", str(text).lower())
    if match is None or match.group(2) not in _UNITS:
        raise ValueError(f"not a memory size: {text!r} (examples: 512MiB, 2GB, 1000000)")
    return int(float(match.group(1)) * _UNITS[match.group(2)])


def format_bytes(n: float) -> str:
    """``41943040`` -> ``"40.0 MiB"``.

    :param n: a number of bytes
    """
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(value) < 1024 or unit == "PiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def _cgroup_free() -> int | None:
    """Bytes left under a cgroup v2 memory limit, None when there is none."""
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current") as f:
            return max(int(limit) - int(f.read().strip()), 0)
    except (OSError, ValueError):
        return None


def available_memory() -> int | None:
    """Bytes of memory available to new allocations, None if the system does not say.

    ``MemAvailable`` of ``/proc/meminfo`` (free memory plus reclaimable caches), else free
    physical pages; capped by what a cgroup v2 limit leaves.
    """
    avail: int | None = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            avail = None
    cgroup = _cgroup_free()
    if cgroup is not None:
        avail = cgroup if avail is None else min(avail, cgroup)
    return avail


def memory_budget() -> int | None:
    """Bytes one allocation may take: ``HIEM_MEMORY_LIMIT`` if set, else :data:`MEMORY_FRACTION` of
    :func:`available_memory` (None: unknown, nothing is checked)."""
    limit = os.environ.get(MEMORY_LIMIT_VARIABLE)
    if limit:
        try:
            return parse_bytes(limit)
        except ValueError as exc:
            raise ValueError(f"{MEMORY_LIMIT_VARIABLE}: {exc}") from None
    avail = available_memory()
    return None if avail is None else int(avail * MEMORY_FRACTION)


def largest_fitting(need: Callable[[int], int], low: int, high: int, budget: int) -> int | None:
    """The largest value in ``[low, high]`` whose ``need`` fits the budget (``need`` non-decreasing).

    :param need: bytes needed for a value
    :param low: smallest valid value
    :param high: largest value to consider
    :param budget: bytes available
    :return: the value, or None when even ``low`` does not fit
    """
    if need(low) > budget:
        return None
    while low < high:
        mid = (low + high + 1) // 2
        if need(mid) <= budget:
            low = mid
        else:
            high = mid - 1
    return low


def check_memory(
    need: Callable[..., int],
    sizes: Mapping[str, int],
    what: str,
    minimums: Mapping[str, int] | None = None,
    budget: int | None = None,
) -> int:
    """Raise :class:`InsufficientMemoryError` unless ``need(**sizes)`` bytes fit the memory budget.

    The message names every size argument with its value, the bytes needed and available, and
    for each argument the largest value that fits with the others as given.

    :param need: bytes needed, as a function of the size arguments (non-decreasing in each)
    :param sizes: argument name -> value, as the caller spells the argument
    :param what: what would be allocated, for the message ("the observation cache of 4,384 poses")
    :param minimums: smallest valid value of each argument (default 1)
    :param budget: bytes available (default: :func:`memory_budget`)
    :return: the bytes needed
    """
    total = int(need(**sizes))
    budget = memory_budget() if budget is None else budget
    if budget is None or total <= budget:
        return total
    minimums = minimums or {}
    given = ", ".join(f"{name}={value}" for name, value in sizes.items())
    hints = []
    for name, value in sizes.items():
        low = int(minimums.get(name, 1))

        def need_of(v: int, name: str = name) -> int:
            return int(need(**{**sizes, name: v}))

        best = largest_fitting(need_of, low, max(int(value), low), budget)
        others = [f"{k}={v}" for k, v in sizes.items() if k != name]
        at = f" (with {', '.join(others)})" if others else ""
        hints.append(f"the largest {name} that fits is {best}{at}" if best is not None else f"no {name} fits{at}")
    limited = bool(os.environ.get(MEMORY_LIMIT_VARIABLE))
    source = MEMORY_LIMIT_VARIABLE if limited else f"{MEMORY_FRACTION:.0%} of the memory available"
    raise InsufficientMemoryError(
        f"{given} would need {format_bytes(total)} for {what}, but {format_bytes(budget)} is available "
        f"({source}); " + "; ".join(hints)
    )


__all__ = [
    "MEMORY_FRACTION",
    "MEMORY_LIMIT_VARIABLE",
    "InsufficientMemoryError",
    "available_memory",
    "check_memory",
    "format_bytes",
    "largest_fitting",
    "memory_budget",
    "parse_bytes",
]
