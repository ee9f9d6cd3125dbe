import errno
import json
import os
import runpy
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sandwich_rl.locking import LOCK_FILE, MIN_FREE_MB_ENV, RunLock, RunLockedError, _start_time, command_lock, replace_file

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def _write_lock(directory: Path, pid: int, start_time=None) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    holder = {"pid": pid, "host": socket.gethostname(), "start_time": start_time, "started": "earlier",
              "command": "python recipes/evaluate.py --out there"}
    (directory / LOCK_FILE).write_text(json.dumps(holder))


@pytest.fixture
def live_holder(tmp_path):
    """A run directory locked by another live process."""
    # SIGHUP at its default (a run under nohup would pass its SIG_IGN on): a signal sent to it shows
    child = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGHUP, "
                              "signal.SIG_DFL); print('ready', flush=True); time.sleep(60)"], stdout=subprocess.PIPE)
    assert child.stdout.readline() == b"ready\n"  # its handler is set before anyone can signal it
    try:
        _write_lock(tmp_path / "run", child.pid, _start_time(child.pid))
        yield tmp_path / "run", child.pid
    finally:
        child.kill()
        child.wait()
        child.stdout.close()


def test_a_held_directory_is_refused_with_the_holders_name(live_holder):
    run, pid = live_holder
    with pytest.raises(RunLockedError, match=f"in use by pid {pid} on {socket.gethostname()}.*evaluate.py"):
        RunLock(run).acquire()


def test_the_lock_is_released_on_exit_even_after_an_exception(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with RunLock(tmp_path):
            assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
            raise KeyboardInterrupt
    assert not (tmp_path / LOCK_FILE).exists()


def test_stale_locks_are_reclaimed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _write_lock(tmp_path / "dead", dead.pid)  # its process is gone
    _write_lock(tmp_path / "reused", os.getpid(), start_time="1")  # the pid now belongs to a later process
    (tmp_path / "torn").mkdir()
    (tmp_path / "torn" / LOCK_FILE).write_text('{"pid": ')  # killed while writing it
    old = time.time() - 3600
    os.utime(tmp_path / "torn" / LOCK_FILE, (old, old))
    for name in ("dead", "reused", "torn"):
        with RunLock(tmp_path / name):
            assert json.loads((tmp_path / name / LOCK_FILE).read_text())["pid"] == os.getpid()


RECIPE_ARGV = [
    ("evaluate.py", ["--conditions", "medium_maze/none", "--arms", "frozen", "--out", "{run}"]),
    ("pretrain.py", ["--data", "nowhere", "--run-dir", "{run}", "--out", "nowhere"]),
    ("collect.py", ["--task", "medium_maze", "--episodes", "1", "--image-size", "16", "--out", "{run}"]),
]


@pytest.mark.parametrize("recipe, argv", RECIPE_ARGV)
def test_a_second_recipe_into_a_live_runs_directory_is_refused(live_holder, monkeypatch, recipe, argv):
    run, pid = live_holder
    monkeypatch.setattr(sys, "argv", [recipe] + [a.format(run=run) for a in argv])
    with pytest.raises(SystemExit, match=f"{run} is in use by pid {pid}"):
        runpy.run_path(str(RECIPES / recipe), run_name="__main__")
    assert json.loads((run / LOCK_FILE).read_text())["pid"] == pid  # the holder's lock is untouched



def _run_recipe(monkeypatch, recipe, argv, run):
    monkeypatch.setattr(sys, "argv", [recipe] + [a.format(run=run) for a in argv])
    runpy.run_path(str(RECIPES / recipe), run_name="__main__")


READ_ONLY = Path("/sys/kernel")  # a directory not even root can write to, on Linux


@pytest.mark.skipif(not READ_ONLY.is_dir(), reason="needs Linux's /sys")
@pytest.mark.parametrize("recipe, argv", RECIPE_ARGV)
def test_a_read_only_run_directory_is_refused_before_any_work(monkeypatch, recipe, argv):
    with pytest.raises(SystemExit, match=f"cannot write to the run directory {READ_ONLY}"):
        _run_recipe(monkeypatch, recipe, argv, READ_ONLY)


@pytest.mark.parametrize("recipe, argv", RECIPE_ARGV)
def test_a_nearly_full_disk_is_refused_before_any_work(monkeypatch, tmp_path, recipe, argv):
    monkeypatch.setenv(MIN_FREE_MB_ENV, str(1e12))  # more than any disk has
    with pytest.raises(SystemExit, match="MiB free on the file system of .*: free some space"):
        _run_recipe(monkeypatch, recipe, argv, tmp_path / "run")
    assert not (tmp_path / "run" / LOCK_FILE).exists()


def test_a_disk_that_fills_up_mid_run_keeps_the_records_and_says_how_to_resume(tmp_path):
    from sandwich_rl.evaluation import RecordStore

    store = RecordStore(tmp_path)
    record = {"condition": "medium_maze/none", "arm": "frozen", "seed": 0, "episode": 0}
    with pytest.raises(SystemExit, match="stopped: No space left on device.*intact.*same command again"):
        with command_lock(tmp_path, "evaluation"):
            store.write(record)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(store.cell_file("medium_maze/none", "frozen", 0)))
    assert store.load() == [record] and not (tmp_path / LOCK_FILE).exists()  # kept, and the lock released
    with pytest.raises(ValueError):  # other errors pass through unchanged
        with command_lock(tmp_path, "evaluation"):
            raise ValueError("not a disk problem")


def test_the_lock_file_names_its_holder_and_the_refusal_says_it_word_for_word(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["recipes/evaluate.py", "--out", str(tmp_path)])
    with RunLock(tmp_path, "evaluation") as lock:
        holder = json.loads((tmp_path / LOCK_FILE).read_text())
        assert set(holder) == {"pid", "host", "start_time", "started", "command"}
        assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
        assert holder["start_time"] == _start_time(os.getpid()) and holder["command"] == f"recipes/evaluate.py --out {tmp_path}"
        assert time.strptime(holder["started"], "%Y-%m-%d %H:%M:%S")
        assert (tmp_path / LOCK_FILE).stat().st_mode & 0o777 == 0o644
        holder.update(pid=os.getpid() + 10**6, host="elsewhere")  # another machine's run: cannot tell, so live
        (tmp_path / LOCK_FILE).write_text(json.dumps(holder))
        with pytest.raises(RunLockedError) as refused:
            RunLock(tmp_path, "training").acquire()
        assert str(refused.value) == (
            f"{tmp_path} is in use by pid {os.getpid() + 10**6} on elsewhere since {holder['started']} "
            f"(recipes/evaluate.py --out {tmp_path}): wait for that training to end, or use another directory "
            f"(a dead holder's {tmp_path / LOCK_FILE} is reclaimed on its own)")
        lock.release()  # the file is another holder's now: left in place
        assert json.loads((tmp_path / LOCK_FILE).read_text())["host"] == "elsewhere"
        lock.release()  # twice: nothing more


def test_a_live_holder_without_a_recorded_start_time_is_refused(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _write_lock(tmp_path, child.pid, start_time=None)
        with pytest.raises(RunLockedError, match=f"in use by pid {child.pid}"):
            RunLock(tmp_path).acquire()
    finally:
        child.kill()
        child.wait()


def test_the_start_time_is_the_processs_start_in_clock_ticks_since_boot():
    if not Path("/proc/self/stat").is_file():
        pytest.skip("needs Linux's /proc")
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        started = int(_start_time(child.pid)) / os.sysconf("SC_CLK_TCK")
        assert abs(uptime - started) < 5.0  # it started just now
        assert _start_time(child.pid) == _start_time(child.pid)
    finally:
        child.kill()
        child.wait()
    assert _start_time(child.pid) is None  # gone


def test_a_half_written_lock_is_waited_for_while_young_and_reclaimed_after_the_grace(tmp_path):
    from sandwich_rl import locking

    for name, age, taken in (("young", locking._PARTIAL_GRACE_S - 5, False), ("old", locking._PARTIAL_GRACE_S + 5, True)):
        (tmp_path / name).mkdir()
        (tmp_path / name / LOCK_FILE).write_text('{"pid": ')
        then = time.time() - age
        os.utime(tmp_path / name / LOCK_FILE, (then, then))
        if taken:
            with RunLock(tmp_path / name):
                assert json.loads((tmp_path / name / LOCK_FILE).read_text())["pid"] == os.getpid()
        else:
            t0 = time.monotonic()
            with pytest.raises(RunLockedError, match=f"^could not take {tmp_path / name / LOCK_FILE}: it keeps changing hands$"):
                RunLock(tmp_path / name).acquire()
            assert time.monotonic() - t0 >= 5 * 0.2 - 0.05  # five tries, 0.2 s apart
            assert (tmp_path / name / LOCK_FILE).read_text() == '{"pid": '  # not taken from its writer


def test_the_free_space_floor_and_the_probe(tmp_path, monkeypatch):
    import shutil

    from sandwich_rl.locking import RunDirectoryError, check_run_directory

    run = check_run_directory(tmp_path / "a" / "b", min_free_mb=1)
    assert run == tmp_path / "a" / "b" and list(run.iterdir()) == []  # created, the probe removed
    free = shutil.disk_usage(tmp_path).free / 2**20
    with pytest.raises(RunDirectoryError) as refused:
        check_run_directory(tmp_path, min_free_mb=free * 4)
    assert refused.value.errno == errno.ENOSPC and str(refused.value).endswith(
        f"needs at least {free * 4:.0f} MiB: free some space or use another directory ($SANDWICH_RL_MIN_FREE_MB sets "
        "the floor)")
    monkeypatch.setenv(MIN_FREE_MB_ENV, "0")  # the variable overrides the command's floor, both ways
    assert check_run_directory(tmp_path, min_free_mb=free * 4) == tmp_path


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EROFS])
def test_every_disk_error_mid_run_ends_the_command_with_how_to_resume(tmp_path, code):
    with pytest.raises(SystemExit) as stopped:
        with command_lock(tmp_path, "collection"):
            raise OSError(code, os.strerror(code))
    assert str(stopped.value) == (
        f"the collection in {tmp_path} stopped: {os.strerror(code)}. What was written before is intact (records are "
        "whole lines, checkpoints are replaced atomically): free some space and run the same command again to resume")
    assert not (tmp_path / LOCK_FILE).exists()
    with pytest.raises(OSError, match="Permission denied"):  # not a disk's: passes through
        with command_lock(tmp_path, "collection"):
            raise OSError(errno.EACCES, os.strerror(errno.EACCES))


def test_the_free_space_is_counted_in_mib_against_a_floor_of_none_by_default(tmp_path, monkeypatch):
    import shutil

    from sandwich_rl import locking
    from sandwich_rl.locking import RunDirectoryError, check_run_directory

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.delenv(MIN_FREE_MB_ENV, raising=False)
    monkeypatch.setattr(locking.shutil, "disk_usage", lambda d: usage._replace(free=2**19))  # half a MiB
    assert check_run_directory(tmp_path) == tmp_path  # no floor unless the command sets one
    monkeypatch.setattr(locking.shutil, "disk_usage", lambda d: usage._replace(free=3 * 2**20))
    assert check_run_directory(tmp_path, min_free_mb=3) == tmp_path  # exactly the floor: enough
    with pytest.raises(RunDirectoryError, match=rf"^\[Errno {errno.ENOSPC}\] only 3 MiB free on the file system of .*needs at least 4 MiB"):
        check_run_directory(tmp_path, min_free_mb=3.5)


def test_an_unwritable_directory_is_refused_with_the_systems_reason(tmp_path, monkeypatch):
    from sandwich_rl.locking import RunDirectoryError, check_run_directory

    def read_only(self, data):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(Path, "write_bytes", read_only)
    with pytest.raises(RunDirectoryError) as refused:
        check_run_directory(tmp_path / "run")
    assert refused.value.errno == errno.EROFS
    assert str(refused.value) == (f"[Errno {errno.EROFS}] cannot write to the run directory {tmp_path / 'run'} "
                                  f"({os.strerror(errno.EROFS)}): choose a writable --out / run directory")


def test_the_start_time_is_read_after_the_last_parenthesis_of_the_command_name(monkeypatch):
    from sandwich_rl import locking

    fields = " ".join(["S"] + [str(i) for i in range(4, 22)] + ["424242"] + ["0"] * 30)  # field 22: 424242

    class Stat:
        def __init__(self, path):
            self.path = path

        def read_text(self):
            return f"77 (a (strange) name) {fields}\n"

    monkeypatch.setattr(locking, "Path", Stat)
    assert locking._start_time(77) == "424242"


def test_a_refusal_leaves_the_holder_running_and_names_a_run_by_default(live_holder):
    run, pid = live_holder
    with pytest.raises(RunLockedError, match="wait for that run to end"):
        RunLock(run).acquire()
    holder = json.loads((run / LOCK_FILE).read_text())
    del holder["pid"]  # a lock that names no process: not taken
    (run / LOCK_FILE).write_text(json.dumps(holder))
    with pytest.raises(RunLockedError, match="in use by pid None"):
        RunLock(run).acquire()
    time.sleep(0.2)
    if Path(f"/proc/{pid}/stat").is_file():  # asked whether it lives, not signalled: still running
        assert Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in "RSD"


def test_a_lock_is_released_only_by_the_lock_that_took_it(tmp_path):
    nested = tmp_path / "a" / "b" / "c"
    first = RunLock(nested).acquire()  # its parents created
    bystander = RunLock(nested)
    bystander.release()  # never acquired: the holder's file stays
    assert (nested / LOCK_FILE).exists()
    first.release()
    second = RunLock(nested).acquire()  # this process again
    first.release()  # released already: does not take the second one's lock away
    assert json.loads((nested / LOCK_FILE).read_text())["pid"] == os.getpid()
    second.release()
    assert not (nested / LOCK_FILE).exists()


def test_taking_a_lock_survives_the_races_with_other_processes(tmp_path, monkeypatch):
    from sandwich_rl import locking

    sleeps = []
    monkeypatch.setattr(locking.time, "sleep", sleeps.append)
    (tmp_path / "young").mkdir()
    (tmp_path / "young" / LOCK_FILE).write_text("")  # being written by its holder
    with pytest.raises(RunLockedError, match="keeps changing hands"):
        RunLock(tmp_path / "young").acquire()
    assert sleeps == [0.2] * 5  # five tries, 0.2 s apart

    real_open, raced = os.open, []

    def released_meanwhile(path, *args):  # the holder released between our try and our read
        if not raced:
            raced.append(path)
            raise FileExistsError(path)
        return real_open(path, *args)

    monkeypatch.setattr(locking.os, "open", released_meanwhile)
    with RunLock(tmp_path / "race"):
        assert raced and (tmp_path / "race" / LOCK_FILE).exists()
    monkeypatch.setattr(locking.os, "open", real_open)

    vanished = []  # a half-written lock whose writer removed it before we looked at its age
    real_holder = RunLock._holder
    monkeypatch.setattr(RunLock, "_holder", lambda self: None if not vanished and not vanished.append(1)
                        else real_holder(self))
    (tmp_path / "gone").mkdir()
    (tmp_path / "gone" / LOCK_FILE).write_text("{")
    real_stat = Path.stat

    def stat_once_missing(self, *a, **k):
        if self.name == LOCK_FILE and vanished == [1]:
            vanished.append(2)
            self.unlink()
            raise FileNotFoundError(self)
        return real_stat(self, *a, **k)

    monkeypatch.setattr(Path, "stat", stat_once_missing)
    with RunLock(tmp_path / "gone"):
        assert json.loads((tmp_path / "gone" / LOCK_FILE).read_text())["pid"] == os.getpid()
    monkeypatch.setattr(Path, "stat", real_stat)
    monkeypatch.setattr(RunLock, "_holder", real_holder)

    _write_lock(tmp_path / "stale", pid=-5)  # a dead holder's lock that another process reclaims first

    def dead_and_reclaimed(holder):
        (tmp_path / "stale" / LOCK_FILE).unlink()
        return False

    monkeypatch.setattr(locking, "_alive", dead_and_reclaimed)
    with RunLock(tmp_path / "stale"):
        assert json.loads((tmp_path / "stale" / LOCK_FILE).read_text())["pid"] == os.getpid()


def test_a_release_after_the_file_vanished_does_not_raise(tmp_path, monkeypatch):
    lock = RunLock(tmp_path).acquire()
    (tmp_path / LOCK_FILE).unlink()  # removed by hand while held
    monkeypatch.setattr(RunLock, "_holder", lambda self: {"pid": os.getpid()})
    lock.release()


def test_a_pid_that_now_belongs_to_an_older_process_is_reclaimed_even_for_pid_1(tmp_path):
    if _start_time(1) is None:
        pytest.skip("needs Linux's /proc")
    _write_lock(tmp_path, pid=1, start_time="-5")  # pid 1 started at boot, not at the lock's "-5"
    with RunLock(tmp_path):
        assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
    _write_lock(tmp_path, pid=0)
    with pytest.raises(RunLockedError, match="in use by pid 0"):  # names no process: cannot tell
        RunLock(tmp_path).acquire()


def test_replace_file_writes_the_text_whole_through_a_synced_temporary(tmp_path, monkeypatch):
    path = tmp_path / "progress.json"
    path.write_text("old")
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(Path(f"/proc/self/fd/{fd}").resolve().name),
                                                 real_fsync(fd)))
    assert replace_file(path, "new ✓") == path
    assert path.read_text() == "new ✓"
    assert synced == ["progress.json.tmp"]  # the temporary, before the rename
    assert sorted(p.name for p in tmp_path.iterdir()) == ["progress.json"]
    replace_file(str(tmp_path / "other.json"), "")
    assert (tmp_path / "other.json").read_text() == ""


def test_a_write_killed_before_its_rename_leaves_the_previous_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "sweep.json"
    path.write_text('{"runs": [1, 2]}')

    def disk_full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space left"):
        replace_file(path, '{"runs": [1, 2, 3]}')
    assert path.read_text() == '{"runs": [1, 2]}'


def test_replace_file_writes_bytes_and_gives_its_check_the_temporary_before_the_rename(tmp_path):
    path = tmp_path / "seed0.jsonl.gz"
    path.write_bytes(b"old")
    seen = []
    assert replace_file(path, b"\x1f\x8b new", tmp_suffix=".tmp.gz", check=lambda tmp: seen.append(
        (tmp.name, tmp.read_bytes(), path.read_bytes()))) == path
    assert seen == [("seed0.jsonl.gz.tmp.gz", b"\x1f\x8b new", b"old")]  # synced whole, not yet renamed
    assert path.read_bytes() == b"\x1f\x8b new" and sorted(p.name for p in tmp_path.iterdir()) == ["seed0.jsonl.gz"]

    def refuse(tmp):
        raise SystemExit(f"{tmp.name} would not read back")

    with pytest.raises(SystemExit, match=r"^seed0.jsonl.gz.tmp.gz would not read back$"):
        replace_file(path, b"torn", tmp_suffix=".tmp.gz", check=refuse)
    assert path.read_bytes() == b"\x1f\x8b new" and sorted(p.name for p in tmp_path.iterdir()) == ["seed0.jsonl.gz"]


    def remove_then_refuse(tmp):  # a check that cleans up after itself: its own error still reaches the caller
        tmp.unlink()
        raise ValueError("refused")

    with pytest.raises(ValueError, match="^refused$"):
        replace_file(path, b"torn", check=remove_then_refuse)
    assert path.read_bytes() == b"\x1f\x8b new"
