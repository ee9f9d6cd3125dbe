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

from sandwich_rl.locking import LOCK_FILE, MIN_FREE_MB_ENV, RunLock, RunLockedError, _start_time, command_lock

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def _write_lock(directory: Path, pid: int, start_time=None) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    holder = {"pid": pid, "host": socket.gethostname(), "start_time": start_time, "started": "earlier",
              "command": "python recipes/evaluate.py --out there"}
    (directory / LOCK_FILE).write_text(json.dumps(holder))


@pytest.fixture
def live_holder(tmp_path):
    """A run directory locked by another live process."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _write_lock(tmp_path / "run", child.pid, _start_time(child.pid))
        yield tmp_path / "run", child.pid
    finally:
        child.kill()
        child.wait()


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
