"""An exclusive lock per output folder, so that two runs never write into the same results.

The lock of ``<parent>/<name>`` is the file ``<parent>/.<name>.lock`` beside it; it covers the folder and
its hidden work folder ``.<name>.partial``.  The file records its holder as JSON -- process id, host, start
time and command line -- so that a refused run can say who holds the folder.

The lock itself is a ``flock`` on the open file: the kernel drops it when the holder ends in any way,
SIGKILL and power loss included, so a lock file whose lock nobody holds was left by a run that is gone, and
the next run takes it over (and says so).  The holder deletes the file when it releases the lock; a run that
acquired the lock on a file that has meanwhile been deleted or replaced starts again, so two runs never both
hold it.  Where ``flock`` is not available (some network file systems, Windows) the file is created
exclusively instead, and it is stale when its process is no longer alive on this host (process start times
are compared, so a recycled pid does not count); a lock written on another host is then left to the user.
"""
from __future__ import annotations

import errno
import json
import os
import socket
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

from cardiac_nlp.errors import FolderInUseError, InputError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

#: errno values meaning "this file system does not do flock" (then the exclusive-create protocol is used)
_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


def lock_path(folder: str | os.PathLike) -> Path:
    """The lock file of the output folder ``folder``: ``<parent>/.<name>.lock``."""
    folder = Path(os.path.abspath(os.fspath(folder)))
    return folder.parent / f".{folder.name}.lock"


def _process_start(pid: int) -> str | None:
    """Start time of process ``pid`` in clock ticks since boot (Linux), to tell a recycled pid apart."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]


def _alive(pid: int) -> bool:
    if os.name == "nt":  # os.kill would terminate the process there: assume it is alive
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. PermissionError: it exists, as another user's process
        return True
    return True


@dataclass
class LockHolder:
    """Who holds (or held) an output folder."""

    pid: int
    host: str
    started: str  # ISO 8601 with the UTC offset
    command: str = ""
    process_start: str | None = None

    @classmethod
    def this_process(cls, command: str | None = None) -> "LockHolder":
        return cls(pid=os.getpid(), host=socket.gethostname(),
                   started=datetime.now().astimezone().isoformat(timespec="seconds"), command=command or "",
                   process_start=_process_start(os.getpid()))

    @classmethod
    def parse(cls, text: str) -> "LockHolder | None":
        try:
            data = json.loads(text)
            return cls(pid=int(data["pid"]), host=str(data["host"]), started=str(data["started"]),
                       command=str(data.get("command", "")), process_start=data.get("process_start"))
        except (ValueError, KeyError, TypeError):
            return None

    def dumps(self) -> str:
        return json.dumps(asdict(self)) + "\n"

    def describe(self) -> str:
        """``pid 4242 on host node1, started 2025-03-01 14:05:09, 3 min ago: cardiac-nlp shear fit ...``"""
        try:
            start = datetime.fromisoformat(self.started)
            age = max(0.0, (datetime.now(start.tzinfo) - start).total_seconds())
            when = f"{start:%Y-%m-%d %H:%M:%S}, {_age(age)} ago"
        except (ValueError, TypeError):
            when = self.started
        text = f"pid {self.pid} on host {self.host}, started {when}"
        if self.command:
            command = self.command if len(self.command) <= 100 else self.command[:97] + "..."
            text += f": {command}"
        return text

    def is_gone(self) -> bool:
        """True when the holder is known to have ended (only decidable on its own host)."""
        if self.host != socket.gethostname():
            return False
        if not _alive(self.pid):
            return True
        return self.process_start is not None and _process_start(self.pid) not in (None, self.process_start)


def _age(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"


class FolderLock:
    """The exclusive lock of one output folder (see the module docstring).

    ``with FolderLock(folder, command="cardiac-nlp ...") as lock:`` or ``acquire()`` / ``release()``.
    ``acquire`` raises :class:`~cardiac_nlp.errors.FolderInUseError` (an InputError: the CLI exits 2 with one
    line) when another run holds the folder.  After it, ``taken_over`` is the recorded holder of a stale lock
    this run took over (None if there was none), for the caller to report.  A second ``FolderLock`` of the
    same folder is refused even in the same process.
    """

    def __init__(self, folder: str | os.PathLike, *, command: str | None = None):
        self.folder = Path(os.path.abspath(os.fspath(folder)))
        self.path = lock_path(self.folder)
        self.command = command
        self.holder: LockHolder | None = None
        self.taken_over: LockHolder | None = None
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    # -- acquiring --------------------------------------------------------------------------------------

    def acquire(self) -> "FolderLock":
        if self.held:
            return self
        try:
            if fcntl is not None and self._acquire_flock():
                return self
            self._acquire_exclusive()
        except OSError as exc:
            raise InputError(f"cannot create the lock file {self.path.name} ({exc.strerror or exc})",
                             source=str(self.folder), field="out", fix="choose a writable --out") from None
        return self

    def _acquire_flock(self) -> bool:
        """Acquire through flock; False when the file system does not support it."""
        for _ in range(100):
            try:
                fd, created = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644), True
            except FileExistsError:
                try:
                    fd, created = os.open(self.path, os.O_RDWR), False
                except FileNotFoundError:
                    continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    self._refuse(self._read_holder())
                if exc.errno in _NO_FLOCK:
                    if created:  # leave the file to the exclusive-create protocol
                        os.unlink(self.path)
                    return False
                raise
            try:
                same = os.path.samestat(os.stat(self.path), os.fstat(fd))
            except FileNotFoundError:
                same = False
            if not same:  # the previous holder deleted the file while we waited on it: start again
                os.close(fd)
                continue
            previous = LockHolder.parse(_read_all(fd))
            self._own(fd, previous)
            return True
        raise OSError(errno.EAGAIN, "the lock file keeps changing")

    def _acquire_exclusive(self) -> None:
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                holder = self._read_holder()
                if holder is None or not holder.is_gone():
                    self._refuse(holder, stale_fix=True)
                self._remove_stale(holder)
                continue
            self._own(fd, self.taken_over)
            return
        self._refuse(self._read_holder(), stale_fix=True)

    def _remove_stale(self, holder: LockHolder) -> None:
        """Delete the lock file of the gone ``holder`` -- unless another run replaced it meanwhile."""
        aside = self.path.with_name(f"{self.path.name}.stale-{os.getpid()}")
        try:
            os.replace(self.path, aside)
        except FileNotFoundError:
            return
        moved = LockHolder.parse(_read_text(aside))
        if moved is not None and (moved.pid, moved.host, moved.started) != (holder.pid, holder.host,
                                                                            holder.started):
            os.replace(aside, self.path)  # a live lock was just written: put it back
            self._refuse(moved, stale_fix=True)
        os.unlink(aside)
        self.taken_over = holder

    def _own(self, fd: int, previous: LockHolder | None) -> None:
        """Record this process as the holder in the locked file ``fd``."""
        holder = LockHolder.this_process(self.command)
        try:
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, holder.dumps().encode("utf-8"))
            os.fsync(fd)
        except OSError:
            os.unlink(self.path)
            os.close(fd)
            raise
        self.holder = holder
        self._fd = fd
        if previous is not None:
            self.taken_over = previous

    def _read_holder(self) -> LockHolder | None:
        """The holder recorded in the lock file (it is written right after locking: retry briefly)."""
        for attempt in range(20):
            holder = LockHolder.parse(_read_text(self.path))
            if holder is not None:
                return holder
            time.sleep(0.02 * (attempt + 1))
        return None

    def _refuse(self, holder: LockHolder | None, *, stale_fix: bool = False):
        who = holder.describe() if holder is not None else "its details are unreadable"
        fix = "wait for it to finish, or choose another --out"
        if stale_fix:
            fix += f"; if that run has ended, delete {self.path}"
        raise FolderInUseError(f"another run is using this output folder ({who})", source=str(self.folder),
                               field="out", fix=fix, holder=holder)

    # -- releasing --------------------------------------------------------------------------------------

    def release(self) -> None:
        """Delete the lock file and drop the lock (delete first, so a waiting run sees a fresh file)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if os.path.samestat(os.stat(self.path), os.fstat(fd)):
                os.unlink(self.path)
        except OSError:
            pass
        os.close(fd)

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.release()
        return False


def _read_all(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while True:
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        chunks.append(chunk)
    return b"".join(chunks).decode("utf-8", "replace")


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


__all__ = ["FolderLock", "LockHolder", "lock_path"]
