"""Packs run directories written in the per-episode layout (``records/<condition>/<arm>/seed<s>/ep<e>.json``)
into one JSON-lines file per cell (``records/<condition>/<arm>/seed<s>.jsonl``, the current layout).

    python -m scripts.maintenance.pack_records results/cpu/medium_maze results/frozen/pusht ...
    python -m scripts.maintenance.pack_records --archive results/candidates/pusht_object ...

Each cell is checked before its episode files are removed: the packed file must read back as
exactly the records it replaces, in the same order. Every cell file is also rewritten with the
floats at float32 precision (:func:`sandwich_rl.evaluation.record_line`, as new records are
written), checked to read back as the same records with every float equal in float32.
With ``--archive``, every cell file is then compressed into ``seed<s>.jsonl.gz`` (about a third of
its bytes), which :class:`~sandwich_rl.evaluation.RecordStore` and the scripts that take cell files
(``--pairs``) read as the plain file; a run that plays more episodes of an archived cell appends
them to a new plain file beside it, and archiving again folds them in.
"""
import argparse
import gzip
import json
from pathlib import Path

import numpy as np

from sandwich_rl.evaluation import RecordStore, record_line
from sandwich_rl.locking import replace_file


def pack(root: Path) -> int:
    """Packs every legacy cell under ``root``; returns how many episode files it replaced."""
    store, replaced = RecordStore(root), 0
    before = store.load()
    for cell_dir in sorted((root / "records").glob("*/*/seed*")):
        if not cell_dir.is_dir():
            continue
        cond, arm, seed = cell_dir.parent.parent.name, cell_dir.parent.name, int(cell_dir.name[len("seed"):])
        records = store.cell(cond, arm, seed)  # legacy files and any packed lines, by episode
        file = store.cell_file(cond, arm, seed)
        replace_file(file, "".join(json.dumps(records[e]) + "\n" for e in sorted(records)))
        files = sorted(cell_dir.glob("ep*.json"))
        for p in files:
            p.unlink()
        if store.cell(cond, arm, seed) != records:
            raise SystemExit(f"{file} does not read back as the records it packs")
        cell_dir.rmdir()
        replaced += len(files)
    if store.load() != before:
        raise SystemExit(f"{root}: the packed records differ from the originals")
    return replaced


def _same_in_float32(a, b) -> bool:
    if type(a) is float or type(b) is float:
        return a == b or bool(np.float32(a) == np.float32(b)) or (a != a and b != b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_in_float32(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same_in_float32(x, y) for x, y in zip(a, b))
    return a == b


def compact(root: Path) -> int:
    """Rewrites every cell file under ``root`` with float32-precision floats; returns the bytes saved."""
    saved = 0
    for file in sorted((root / "records").glob("*/*/seed*.jsonl")):
        records = RecordStore.read_cell(file, archived=False)
        text = "".join(record_line(r) + "\n" for r in records)
        if text.encode() == file.read_bytes():
            continue
        if not all(_same_in_float32(a, b) for a, b in zip(records, [json.loads(line) for line in text.splitlines()])):
            raise SystemExit(f"{file}: a value would change beyond float32 precision")
        old = file.stat().st_size
        replace_file(file, text)
        saved += old - file.stat().st_size
    return saved


def archive(root: Path) -> int:
    """Compresses every cell file under ``root`` into its archive (``seed<s>.jsonl.gz``, gzip
    level 9, no timestamp: the same records give the same bytes); returns the bytes saved. Each
    archive must read back as exactly the cell's records before the plain file is removed."""
    store, saved = RecordStore(root), 0
    before = store.load()
    for file in sorted((root / "records").glob("*/*/seed*.jsonl")):
        records = RecordStore.read_cell(file)  # an earlier archive's records first, then the file's
        target = RecordStore.archive_file(file)
        old = file.stat().st_size + (target.stat().st_size if target.is_file() else 0)

        def reads_back(tmp: Path, file=file, target=target, records=records) -> None:
            if RecordStore.read_cell(tmp) != records:
                raise SystemExit(f"{target} would not read back as the records of {file}")

        data = gzip.compress("".join(json.dumps(r) + "\n" for r in records).encode(), compresslevel=9, mtime=0)
        # the temporary ends in .gz: read back as an archive, never taken for a cell
        replace_file(target, data, tmp_suffix=".tmp.gz", check=reads_back)
        file.unlink()
        saved += old - target.stat().st_size
    if store.load() != before:
        raise SystemExit(f"{root}: the archived records differ from the originals")
    return saved


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", type=Path, nargs="+", help="run directories (holding records/)")
    p.add_argument("--archive", action="store_true", help="then compress every cell file into seed<s>.jsonl.gz")
    args = p.parse_args(argv)
    for root in args.runs:
        if not (root / "records").is_dir():
            raise SystemExit(f"{root} holds no records/ directory")
        print(f"{root}: {pack(root)} episode files packed, {compact(root) / 1e6:.2f} MB saved at float32 precision")
        if args.archive:
            print(f"{root}: cells archived, {archive(root) / 1e6:.2f} MB saved")


if __name__ == "__main__":
    main()
