import json

import pytest


def test_a_retest_keeps_the_killed_and_decides_the_rest_in_fresh_processes(tmp_path, monkeypatch, capsys):
    pytest.importorskip("mutmut")
    from scripts.maintenance import mutation_scores

    meta = tmp_path / "policy" / "mutants" / "sandwich_rl" / "policy.py.meta"
    meta.parent.mkdir(parents=True)
    codes = {"m__mutmut_1": 1, "m__mutmut_2": 0, "m__mutmut_3": -24, "m__mutmut_4": 0}  # killed, survived, timed out
    meta.write_text(json.dumps({"exit_code_by_key": codes}))
    retested = []

    def fresh(mutants, name, tests, env):
        retested.append(name)
        return "killed" if name == "m__mutmut_2" else "survived"

    monkeypatch.setattr(mutation_scores, "fresh_outcome", fresh)
    rows = mutation_scores.main(["--modules", "policy", "--workdir", str(tmp_path), "--retest"])
    assert retested == ["m__mutmut_2", "m__mutmut_3", "m__mutmut_4"]
    assert rows["policy"] == {"mutants": 4, "killed": 2, "survived": 2, "no_tests": 0, "score": 0.5}
    assert (tmp_path / "policy" / "mutants" / "tests" / "core" / "test_policy.py").is_file()  # today's tests
    assert (tmp_path / "policy" / "survivors.txt").read_text() == "m__mutmut_3: survived\nm__mutmut_4: survived\n"
    with pytest.raises(SystemExit, match=r"^--retest offline: no finished run in "):
        mutation_scores.main(["--modules", "offline", "--workdir", str(tmp_path), "--retest"])
    with pytest.raises(SystemExit):
        mutation_scores.main(["--modules", "policy", "--retest"])
    assert "--retest reads a finished run's scratch copy: give its --workdir" in capsys.readouterr().err


def test_mutmuts_unmutated_run_in_its_parent_skips_the_tests_and_no_other_run_does(monkeypatch):
    import os

    from scripts.maintenance import mutation_scores

    namespace = {"os": os, "pytest": pytest}
    exec(mutation_scores.CLEAN_RUN_HOOK, namespace)

    class Item:
        def __init__(self):
            self.markers = []

        def add_marker(self, marker):
            self.markers.append(marker)

    for value, skipped in (("", True), ("sandwich_rl.policy.x_f__mutmut_1", False), ("stats", False), (None, False)):
        if value is None:
            monkeypatch.delenv("MUTANT_UNDER_TEST", raising=False)
        else:
            monkeypatch.setenv("MUTANT_UNDER_TEST", value)
        items = [Item(), Item()]
        namespace["pytest_collection_modifyitems"](items)
        assert all(bool(item.markers) == skipped for item in items)
        assert all(m.name == "skip" for item in items for m in item.markers)


def test_a_modules_slow_tests_are_deselected_in_its_runs_and_retests(tmp_path, monkeypatch):
    pytest.importorskip("mutmut")
    from scripts.maintenance import mutation_scores

    assert mutation_scores.deselect_args("policy") == []
    slow = mutation_scores.SLOW["networks"]
    assert mutation_scores.deselect_args("networks") == ["--deselect", slow[0], "--deselect", slow[1]]
    meta = tmp_path / "networks" / "mutants" / "sandwich_rl" / "networks.py.meta"
    meta.parent.mkdir(parents=True)
    meta.write_text(json.dumps({"exit_code_by_key": {"m__mutmut_1": 0}}))
    given = []
    monkeypatch.setattr(mutation_scores, "fresh_outcome", lambda mutants, name, tests, env: given.append(tests) or "killed")
    mutation_scores.main(["--modules", "networks", "--workdir", str(tmp_path), "--retest"])
    assert given == [mutation_scores.TESTS["networks"] + mutation_scores.deselect_args("networks")]
