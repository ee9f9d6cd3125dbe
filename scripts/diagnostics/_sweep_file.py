"""The JSON file of a diagnostic's sweep, written after every episode and read back by ``--resume``.

A sweep plays several runs (a search, a cost's weights) over the same pairs; on the state
references a run of 50 cube pairs takes an hour. :class:`SweepFile` keeps the file a reader
expects (``{"args": ..., <fixed facts>, "runs": [finished runs, in the order asked]}``) and, while a
run is being played, its finished episodes under ``"unfinished"``, so a sweep stopped at any
point loses at most the episode it was playing. ``--resume`` keeps the finished runs, replays
none of the unfinished run's episodes, and refuses a file written with other settings.

Examples:
    >>> import argparse, tempfile
    >>> from pathlib import Path
    >>> path = Path(tempfile.mkdtemp()) / "sweep.json"
    >>> args = argparse.Namespace(episodes=2, json=path, resume=False)
    >>> sweep = SweepFile(path, args, resumable={"json", "resume"}, key_of=lambda run: run_key(run["search"]))
    >>> sweep.episode_done(run_key({}), {"episode": 0, "success": True})
    >>> json.loads(path.read_text())["unfinished"]["episodes"]
    [{'episode': 0, 'success': True}]
    >>> sweep.run_done(run_key({}), {"search": {}, "episodes": [{"episode": 0, "success": True}]})
    >>> resumed = SweepFile(path, argparse.Namespace(episodes=2, json=path, resume=True), {"json", "resume"},
    ...                     key_of=lambda run: run_key(run["search"]))  # doctest: +ELLIPSIS
    --resume: ...sweep.json holds 1 finished run(s)
    >>> resumed.finished(run_key({}))["episodes"]
    [{'episode': 0, 'success': True}]
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from sandwich_rl.locking import replace_file

__all__ = ["SweepFile", "run_key", "write_json"]


def run_key(*parts) -> str:
    """What names one run of a sweep: its parts (a search as given, a cost's weights) whatever the
    order of their keys.

    Examples:
        >>> run_key({"b": 1, "a": 2}, None) == run_key({"a": 2, "b": 1}, None)
        True
    """
    return json.dumps(list(parts), sort_keys=True)


def write_json(path: Path, payload: dict) -> None:
    """``payload`` as indented JSON at ``path``, through a temporary file, so a kill mid-write
    leaves the previous file whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    replace_file(path, json.dumps(payload, indent=1) + "\n")


class SweepFile:
    """A sweep's ``--json`` file (``path``; ``None``: nothing written, nothing resumed).

    Args:
        path (Path or None): the file.
        args (argparse.Namespace): the command's arguments, written as ``"args"`` (as strings).
        resumable (set of str): the arguments a resumed file may differ in (its name, the runs listed).
        key_of (callable): a finished run's :func:`run_key`, from the run as written.

    With ``args.resume`` a missing file starts afresh, and one whose other arguments differ is
    refused, naming each; :attr:`saved` is then the file as read (``None`` without ``--resume``).
    """

    def __init__(self, path: Path | None, args, resumable: set[str], key_of: Callable[[dict], str]):
        self.path, self.args, self.fixed = path, {k: str(v) for k, v in vars(args).items()}, {}
        self.runs: list[dict] = []  # the runs played or kept, in the order asked
        self._finished: dict[str, dict] = {}
        self._unfinished: dict | None = None
        self.saved: dict | None = None
        if not getattr(args, "resume", False):
            return
        if path is None:
            raise SystemExit("--resume reads the finished runs of --json: name the file")
        if not path.exists():
            print(f"--resume: {path} does not exist yet; every run is played", flush=True)
            return
        saved = json.loads(path.read_text())
        theirs = saved.get("args", {})
        differ = sorted(k for k in set(self.args) | set(theirs)
                        if k not in resumable and self.args.get(k) != theirs.get(k))
        if differ:
            raise SystemExit(f"--resume: {path} was written with other settings: "
                             + "; ".join(f"{k} {theirs.get(k)} there, {self.args.get(k)} here" for k in differ))
        self.saved = saved
        self._finished = {key_of(run): run for run in saved.get("runs", [])}
        self._unfinished = saved.get("unfinished")
        started = len(self._unfinished["episodes"]) if self._unfinished else 0
        print(f"--resume: {path} holds {len(self._finished)} finished run(s)"
              + (f" and {started} episode(s) of an unfinished one" if started else ""), flush=True)

    def finished(self, key: str) -> dict | None:
        """The finished run of that key in the resumed file, or ``None``."""
        return self._finished.get(key)

    def played(self, key: str) -> dict[tuple, dict]:
        """The episodes already played of the resumed file's unfinished run, if it is this run, by
        ``(seed, episode)`` (a pair's seed may be absent: ``None``)."""
        if self._unfinished is None or self._unfinished.get("key") != key:
            return {}
        return {(o.get("seed"), o["episode"]): o for o in self._unfinished["episodes"]}

    def episode_done(self, key: str, outcome: dict) -> None:
        """Records one more episode of the run being played, and rewrites the file."""
        if self._unfinished is None or self._unfinished.get("key") != key:
            self._unfinished = {"key": key, "episodes": []}
        self._unfinished["episodes"].append(outcome)
        self._write()

    def run_done(self, key: str, run: dict) -> None:
        """Appends a finished (or kept) run, drops its episodes from ``"unfinished"``, rewrites the file."""
        self.runs.append(run)
        if self._unfinished is not None and self._unfinished.get("key") == key:
            self._unfinished = None
        self._write()

    def _write(self) -> None:
        if self.path is None:
            return
        payload = {"args": self.args, **self.fixed, "runs": self.runs}
        if self._unfinished is not None:
            payload["unfinished"] = self._unfinished
        write_json(self.path, payload)
