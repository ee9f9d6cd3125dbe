"""One run per directory: an exclusive lock file that names its holder.

A run directory (an evaluation grid, a pretraining run, a data collection) is written by one
process at a time; a second command into the same directory would interleave records or
checkpoints. :class:`RunLock` creates ``DIR/.lock`` atomically (``O_EXCL``) holding the pid, the
host, the process's start time and the command, and removes it on exit. A lock left by a process
that has died (killed, machine restarted: its pid is gone, or now belongs to a process that started
later) is reclaimed; one held by a live process is refused with a message naming it.

:func:`command_lock` also checks, before any work, that the directory can be written and that its
file system has the space the command needs (:func:`check_run_directory`), and turns a disk that
fills up or turns read-only during the run into a message that says what was kept: records are
whole fsync'd lines and checkpoints are replaced atomically, so the same command resumes.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

__all__ = ["LOCK_FILE", "MIN_FREE_MB_ENV", "RunDirectoryError", "RunLock", "RunLockedError",
           "check_run_directory", "command_lock", "replace_file"]

LOCK_FILE = ".lock"
_PARTIAL_GRACE_S = 30.0  # a lock file still empty or half-written this long after its creation is stale


MIN_FREE_MB_ENV = "SANDWICH_RL_MIN_FREE_MB"  # overrides every command's free-space floor
_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}


def replace_file(path: str | Path, data: str | bytes, *, tmp_suffix: str = ".tmp",
                 check: Callable[[Path], None] | None = None) -> Path:
    """Writes ``data`` (text, or bytes written as they are) to ``path`` through ``PATH<tmp_suffix>``
    beside it, fsync'd, then renamed over ``path``: a kill at any moment leaves the previous file
    whole or the new one, never a part.

    ``check(tmp)`` may read the synced temporary before the rename and raise to refuse it (an
    archive that does not read back, say): the temporary is removed, ``path`` is left as it was
    and the error goes on to the caller.

    The progress files, scores, sweep files and record archives that a resumed command reads
    back are written so.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "progress.json"
        >>> replace_file(path, '{"completed": 3}').read_text()
        '{"completed": 3}'
        >>> sorted(p.name for p in path.parent.iterdir())
        ['progress.json']
        >>> def refuse(tmp):
        ...     raise ValueError(f"{tmp.name} refused")
        >>> replace_file(path, b"{}", check=refuse)
        Traceback (most recent call last):
        ...
        ValueError: progress.json.tmp refused
        >>> path.read_text(), sorted(p.name for p in path.parent.iterdir())
        ('{"completed": 3}', ['progress.json'])
    """
    path = Path(path)
    tmp = path.with_name(path.name + tmp_suffix)
    with open(tmp, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    if check is not None:
        try:
            check(tmp)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    tmp.replace(path)
    return path


class RunLockedError(RuntimeError):
    """The run directory is locked by another live process."""


class RunDirectoryError(OSError):
    """The run directory cannot be written, or its file system has too little free space."""


def check_run_directory(directory: str | Path, min_free_mb: float = 0.0) -> Path:
    """Creates ``directory`` if needed and checks, by writing a probe file, that it can be written
    and that its file system has at least ``min_free_mb`` MiB free (``$SANDWICH_RL_MIN_FREE_MB``
    overrides the floor).

    Raises:
        RunDirectoryError: naming the directory, what is wrong and what to do.

    Examples:
        >>> import tempfile
        >>> check_run_directory(tempfile.mkdtemp(), min_free_mb=1).is_dir()
        True
        >>> try:
        ...     check_run_directory(tempfile.mkdtemp(), min_free_mb=1e12)
        ... except RunDirectoryError as e:
        ...     print("refused:", "MiB free" in str(e))
        refused: True
    """
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"ok")
        probe.unlink()
    except OSError as e:
        raise RunDirectoryError(e.errno, f"cannot write to the run directory {directory} ({e.strerror or e}): "
                                "choose a writable --out / run directory") from None
    floor = float(os.environ.get(MIN_FREE_MB_ENV, min_free_mb))
    free = shutil.disk_usage(directory).free / 2**20
    if free < floor:
        raise RunDirectoryError(errno.ENOSPC, f"only {free:.0f} MiB free on the file system of {directory}; this "
                                f"command needs at least {floor:.0f} MiB: free some space or use another "
                                f"directory (${MIN_FREE_MB_ENV} sets the floor)")
    return directory


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux ``/proc``), None elsewhere or if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]  # field 22, counted after the command name


def _alive(holder: dict) -> bool:
    if holder.get("host") != socket.gethostname():
        return True  # cannot tell: another machine's process (a shared file system)
    pid = holder.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return True  # names no process: cannot tell (and a signal to pid -1 or 0 would reach a group)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by someone else
    started = _start_time(pid)
    return started is None or holder.get("start_time") in (None, started)


class RunLock:
    """Exclusive lock on a run directory for the life of a ``with`` block.

    Args:
        directory: the run directory (created if missing).
        what: how the holder is described in the refusal (e.g. ``"evaluation"``).

    Raises:
        RunLockedError: another live process holds the directory; the message names its pid,
            host, start and command.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with RunLock(d):
        ...     try:
        ...         RunLock(d).acquire()
        ...     except RunLockedError as e:
        ...         print("refused:", "in use by pid" in str(e))
        refused: True
        >>> with RunLock(d):  # released on exit: free again
        ...     pass
    """

    def __init__(self, directory: str | Path, what: str = "run"):
        self.directory = Path(directory)
        self.file = self.directory / LOCK_FILE
        self.what = what
        self._held = False

    def _holder(self) -> dict | None:
        try:
            return json.loads(self.file.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError):
            return None  # being written, or half-written by a process killed in between

    def acquire(self) -> RunLock:
        self.directory.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "start_time": _start_time(os.getpid()),
              "started": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv)}
        for _ in range(5):
            try:
                fd = os.open(self.file, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder == {}:
                    continue  # released meanwhile
                if holder is None:
                    try:
                        young = time.time() - self.file.stat().st_mtime < _PARTIAL_GRACE_S
                    except FileNotFoundError:
                        continue
                    if young:
                        time.sleep(0.2)
                        continue
                elif _alive(holder):
                    raise RunLockedError(
                        f"{self.directory} is in use by pid {holder.get('pid')} on {holder.get('host')} "
                        f"since {holder.get('started')} ({holder.get('command')}): wait for that {self.what} "
                        f"to end, or use another directory (a dead holder's {self.file} is reclaimed on its own)"
                    ) from None
                self.file.unlink(missing_ok=True)  # stale: its process is gone
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
                f.flush()
                os.fsync(f.fileno())
            self._held = True
            return self
        raise RunLockedError(f"could not take {self.file}: it keeps changing hands")

    def release(self) -> None:
        if self._held:
            holder = self._holder()
            if holder and holder.get("pid") == os.getpid():
                self.file.unlink(missing_ok=True)
            self._held = False

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


@contextmanager
def command_lock(directory: str | Path, what: str, min_free_mb: float = 0.0):
    """:class:`RunLock` for a command line, after :func:`check_run_directory`.

    A locked, unwritable or nearly full directory ends the command with its message before any
    work; a disk that fills up (or turns read-only) during the ``with`` block ends it with a
    message saying that what was written before is intact and the same command resumes.
    """
    try:
        check_run_directory(directory, min_free_mb)
        lock = RunLock(directory, what)
        lock.acquire()
    except (RunLockedError, RunDirectoryError) as e:
        raise SystemExit(str(e)) from None
    try:
        yield lock
    except OSError as e:
        if e.errno not in _DISK_ERRNOS:
            raise
        where = f" ({e.filename})" if e.filename else ""
        raise SystemExit(f"the {what} in {directory} stopped: {e.strerror or e}{where}. What was written before "
                         "is intact (records are whole lines, checkpoints are replaced atomically): free some "
                         "space and run the same command again to resume") from None
    finally:
        lock.release()
