"""One process per run folder: an advisory lock on a file in the folder.

:class:`FolderLock` takes ``fcntl.flock`` on ``<folder>/<name>`` (``run.lock``
for a :class:`~ctrnn_torchrl.learners.SwingUpRun`, ``sweep.lock`` for a sweep's
driver). The operating system releases the lock when its process ends, however
it ends (a SIGKILL, a lost machine's NFS lease), so a lock is never stale; the
file itself stays and holds the holder's pid and host while it is held, nothing
after. On a shared folder (NFS) Linux maps ``flock`` to NFS locks, which every
machine sees. Without ``fcntl`` (Windows) there is no lock.
"""
from __future__ import annotations

import os
import socket
import time
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = ["FolderLock", "FolderInUse"]


class FolderInUse(RuntimeError):
    """Another process holds the folder's lock."""


class FolderLock:
    """An exclusive advisory lock on ``folder/name``, held from :meth:`acquire` to :meth:`release`.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> first, second = FolderLock(folder), FolderLock(folder)
        >>> first.acquire()
        >>> try:
        ...     second.acquire()
        ... except FolderInUse as err:
        ...     print("refused:", "is in use by another process" in str(err))
        refused: True
        >>> first.release()
        >>> second.acquire(); second.release()
    """

    def __init__(self, folder: str | os.PathLike, name: str = "run.lock") -> None:
        self.folder = Path(folder)
        self.path = self.folder / name
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self, *, wait: float = 0.0) -> None:
        """Takes the lock (creating the folder if need be), or :class:`FolderInUse` naming the holder.

        ``wait``: seconds to keep trying while another process holds it (e.g.
        a restarted Ray trial whose previous worker is still winding down).
        """
        if self._fd is not None:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        if fcntl is None:  # pragma: no cover
            self._fd = fd
            return
        deadline = time.monotonic() + max(0.0, float(wait))
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = _read(fd)
                    os.close(fd)
                    waited = f" after waiting {wait:g} s" if wait > 0 else ""
                    raise FolderInUse(
                        f"{self.folder} is in use by another process ({holder or 'pid unknown'} holds {self.path})"
                        f"{waited}: wait for it to end or stop it, or pick another --out."
                    ) from None
                time.sleep(0.2)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        self._fd = fd

    def check_free(self) -> None:
        """:class:`FolderInUse` if another process holds the lock now; creates nothing (no folder, no file)."""
        if self._fd is not None or fcntl is None or not self.path.exists():
            return
        try:
            fd = os.open(self.path, os.O_RDWR)
        except OSError:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
        except BlockingIOError:
            holder = _read(fd)
            raise FolderInUse(f"{self.folder} is in use by another process ({holder or 'pid unknown'} holds "
                              f"{self.path}): wait for it to end or stop it, or pick another --out.") from None
        finally:
            os.close(fd)

    def release(self) -> None:
        """Empties the lock file and releases the lock (a no-op if not held)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass
        finally:
            os.close(fd)  # closing the last descriptor releases the flock

    def __enter__(self) -> "FolderLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def _read(fd: int) -> str:
    try:
        return os.pread(fd, 200, 0).decode(errors="replace").strip()
    except OSError:
        return ""
