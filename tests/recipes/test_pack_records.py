"""Archived record cells (``pack_records --archive``): a third of the bytes, read as before."""
import gzip

from scripts.maintenance.pack_records import main as pack_records
from sandwich_rl.evaluation import RecordStore


def _record(episode, seed=0, arm="frozen", success=False):
    return {"condition": "pusht/none", "arm": arm, "seed": seed, "episode": episode, "success": success,
            "final_distance": 0.1 * episode, "states": [[0.25, 1.5 * episode]], "checkpoint_hash": "abc"}


def test_an_archived_cell_reads_as_the_plain_one_and_takes_later_episodes_beside_it(tmp_path, capsys):
    store = RecordStore(tmp_path)
    for e in range(3):
        store.write(_record(e))
        store.write(_record(e, seed=1, arm="sandwich", success=True))
    plain = store.cell_file("pusht/none", "frozen", 0)
    with open(plain, "a") as f:
        f.write('{"condition": "pusht/none", "epis')  # a run killed mid-write
    before = store.load()
    assert len(before) == 6
    pack_records([str(tmp_path), "--archive"])
    assert "cells archived" in capsys.readouterr().out
    archive = RecordStore.archive_file(plain)
    assert not plain.exists() and archive.name == "seed0.jsonl.gz"
    assert RecordStore(tmp_path).load() == before
    assert RecordStore.has_cell(plain) and RecordStore.read_cell(plain) == before[:3]  # as --pairs reads it
    first = archive.read_bytes()
    assert gzip.decompress(first).decode().count("\n") == 3  # the torn line is not kept

    store.write(_record(3))  # a resumed run: the archive is read, the new episode goes beside it
    assert plain.is_file() and store.exists("pusht/none", "frozen", 0, 1)
    pack_records([str(tmp_path)])  # compacting the plain file leaves the archived episodes out of it
    assert [r["episode"] for r in RecordStore.read_cell(plain, archived=False)] == [3]
    assert [r["episode"] for r in RecordStore(tmp_path).cell("pusht/none", "frozen", 0).values()] == [0, 1, 2, 3]
    pack_records([str(tmp_path), "--archive"])
    assert not plain.exists() and [r["episode"] for r in RecordStore.read_cell(archive)] == [0, 1, 2, 3]
    again = RecordStore(tmp_path / "again")  # the same records, written anew, archive to the same bytes
    for r in RecordStore.read_cell(archive):
        again.write(r)
    pack_records([str(tmp_path / "again"), "--archive"])
    assert RecordStore.archive_file(again.cell_file("pusht/none", "frozen", 0)).read_bytes() == archive.read_bytes()


def test_an_archive_that_would_not_read_back_is_refused_and_the_cell_left_as_it_was(tmp_path, monkeypatch):
    import pytest

    store = RecordStore(tmp_path)
    for e in range(2):
        store.write(_record(e))
    plain = store.cell_file("pusht/none", "frozen", 0)
    text = plain.read_text()
    read_cell = RecordStore.read_cell

    def torn_archive(file, archived=True):  # the archive loses its last record
        records = read_cell(file, archived)
        return records[:-1] if str(file).endswith(".tmp.gz") else records

    monkeypatch.setattr(RecordStore, "read_cell", staticmethod(torn_archive))
    with pytest.raises(SystemExit, match=r"seed0.jsonl.gz would not read back as the records of .*seed0.jsonl$"):
        pack_records([str(tmp_path), "--archive"])
    assert plain.read_text() == text and sorted(p.name for p in plain.parent.iterdir()) == ["seed0.jsonl"]
