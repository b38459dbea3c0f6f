"""Files written atomically: a failure (a full disk, a kill) leaves the old file, no ``.tmp``, and one line saying why."""
from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path
from typing import Callable

__all__ = ["WriteError", "save_atomically", "write_text_atomically", "cause"]


class WriteError(OSError):
    """A file that could not be written; its previous version, if any, is left as it was."""


def cause(err: BaseException) -> str:
    """What went wrong, in a few words: the OS error behind ``err`` if there is one (``torch.save`` wraps it).

    Examples:
        >>> cause(OSError(errno.ENOSPC, "No space left on device"))
        'No space left on device (ENOSPC)'
        >>> cause(RuntimeError("unexpected pos 64 vs 0"))
        'RuntimeError: unexpected pos 64 vs 0'
    """
    seen = set()
    e: BaseException | None = err
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.strerror:
            name = errno.errorcode.get(e.errno, "")
            return f"{e.strerror} ({name})" if name else e.strerror
        e = e.__cause__ or e.__context__
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0][:200]}" if lines else type(err).__name__


def _write(path: str | os.PathLike, fill: Callable, *, what: str, advice: str, error: type[WriteError]) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            fill(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if not isinstance(err, Exception):
            raise
        old = "the previous one is left as it was" if path.exists() else "no earlier one"
        raise error(f"{path}: cannot write the {what} ({cause(err)}); {old}{advice}.") from err


def save_atomically(obj, path: str | os.PathLike, *, what: str = "file", advice: str = "",
                    error: type[WriteError] = WriteError) -> None:
    """``torch.save(obj)`` to ``path`` through ``path.tmp``, flushed and synced before the rename.

    On any failure the ``.tmp`` is removed, ``path`` is left as it was, and
    ``error`` (a :class:`WriteError`) names the file, the cause and ``advice``.
    """
    import torch

    _write(path, lambda f: torch.save(obj, f), what=what, advice=advice, error=error)


def write_text_atomically(path: str | os.PathLike, text: str, *, what: str = "file") -> None:
    """Writes a text file as :func:`save_atomically` does (the old file or the new one, never half of one)."""
    _write(path, lambda f: f.write(text.encode()), what=what, advice="", error=WriteError)
