"""Sizes a run would allocate, checked up front against this machine's memory (one line, not a traceback later)."""
from __future__ import annotations

import os

__all__ = ["available_memory", "check_memory", "human_bytes"]


def available_memory() -> int:
    """Bytes of memory this process could allocate: Linux's ``MemAvailable`` (else the physical memory)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - no sysconf (Windows)
        return 1 << 62


def human_bytes(n: float) -> str:
    """``1536`` -> ``'1.5 KiB'``.

    Examples:
        >>> human_bytes(3 * 2**30), human_bytes(512)
        ('3.0 GiB', '512 B')
    """
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"  # pragma: no cover


def check_memory(nbytes: float, what: str, *, fraction: float = 0.9) -> None:
    """``MemoryError`` naming ``what`` if ``nbytes`` exceed ``fraction`` of the memory available now.

    Examples:
        >>> check_memory(1024, "a small buffer")
        >>> try:
        ...     check_memory(2.0 ** 70, "--buffer 1e21")
        ... except MemoryError as err:
        ...     print(str(err).split(",")[0])
        --buffer 1e21 would need 1024.0 EiB
    """
    limit = fraction * available_memory()
    if nbytes > limit:
        shown = human_bytes(nbytes) if nbytes < 2.0 ** 60 else f"{nbytes / 2.0 ** 60:.1f} EiB"
        raise MemoryError(f"{what} would need {shown}, more than the {human_bytes(limit)} this machine can "
                          f"give it now ({fraction:.0%} of its available memory): ask for less")
