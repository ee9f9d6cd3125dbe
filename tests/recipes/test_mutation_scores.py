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
    with pytest.raises(SystemExit, match=r"^--retest offline: no finished run in "):
        mutation_scores.main(["--modules", "offline", "--workdir", str(tmp_path), "--retest"])
    with pytest.raises(SystemExit):
        mutation_scores.main(["--modules", "policy", "--retest"])
    assert "--retest reads a finished run's scratch copy: give its --workdir" in capsys.readouterr().err
