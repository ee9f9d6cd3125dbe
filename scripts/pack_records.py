"""Packs run directories written in the per-episode layout (``records/<condition>/<arm>/seed<s>/ep<e>.json``)
into one JSON-lines file per cell (``records/<condition>/<arm>/seed<s>.jsonl``, the current layout).

    python -m scripts.pack_records results/cpu/medium_maze results/frozen/pusht ...

Each cell is checked before its episode files are removed: the packed file must read back as
exactly the records it replaces, in the same order.
"""
import argparse
import json
import os
from pathlib import Path

from sandwich_rl.evaluation import RecordStore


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
        tmp = file.with_name(file.name + ".tmp")
        with open(tmp, "w") as f:
            f.writelines(json.dumps(records[e]) + "\n" for e in sorted(records))
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(file)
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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", type=Path, nargs="+", help="run directories (holding records/)")
    args = p.parse_args(argv)
    for root in args.runs:
        if not (root / "records").is_dir():
            raise SystemExit(f"{root} holds no records/ directory")
        print(f"{root}: {pack(root)} episode files packed")


if __name__ == "__main__":
    main()
