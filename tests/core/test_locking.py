import json
import os
import runpy
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sandwich_rl.locking import LOCK_FILE, RunLock, RunLockedError, _start_time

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


@pytest.mark.parametrize("recipe, argv", [
    ("evaluate.py", ["--conditions", "medium_maze/none", "--arms", "frozen", "--out", "{run}"]),
    ("pretrain.py", ["--data", "nowhere", "--run-dir", "{run}", "--out", "nowhere"]),
    ("collect.py", ["--task", "medium_maze", "--episodes", "1", "--image-size", "16", "--out", "{run}"]),
])
def test_a_second_recipe_into_a_live_runs_directory_is_refused(live_holder, monkeypatch, recipe, argv):
    run, pid = live_holder
    monkeypatch.setattr(sys, "argv", [recipe] + [a.format(run=run) for a in argv])
    with pytest.raises(SystemExit, match=f"{run} is in use by pid {pid}"):
        runpy.run_path(str(RECIPES / recipe), run_name="__main__")
    assert json.loads((run / LOCK_FILE).read_text())["pid"] == pid  # the holder's lock is untouched
