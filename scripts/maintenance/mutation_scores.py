"""Mutation scores of the core modules: the share of ``mutmut``'s mutants the fast tests kill.

    pip install mutmut && python -m scripts.maintenance.mutation_scores [--modules metrics buffer ...] [--json OUT]

A mutant is a copy of the code with one small change (``<`` for ``<=``, a constant off by one, a
string altered, an argument dropped); a test suite that still passes on it has not pinned that
behaviour. For each module this copies the tracked tree to a scratch directory, points
``mutmut`` (3.x) at the module and the test files that exercise it (:data:`TESTS`), runs it and
counts the outcomes (for ``world_model``, the rollout path only: :data:`SCOPES`): killed (a test failed, or the mutant timed out), survived, and "no tests"
(no listed test calls the mutated function). The score is killed / all mutants. Nothing is written
to the repository.

A mutant's tests get ``--timeout-multiplier`` × 2 × (their measured time + 1 s) of CPU time before
it counts as timed out (mutmut's default multiplier is 15; a mutant that really hangs then costs
three times as long). With ``--workdir`` the scratch copies are kept
there, one per module, and a rerun after an interruption tests only the mutants not yet tested.
With ``--retest`` and the same ``--workdir``, a finished run's mutants that were not killed are
tested again, each in a fresh pytest process, against the tests as they are now (the killed stay
killed: tests are only added), so a score after new tests costs its survivors' runs, not the module's.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[2]

TESTS = {  # module → the fast tests that exercise it
    "metrics": ["tests/core/test_metrics.py"],
    "buffer": ["tests/core/test_buffer.py"],
    "residuals": ["tests/core/test_residuals.py"],
    "stacked": ["tests/core/test_batched.py", "tests/core/test_arms.py"],
    "arms": ["tests/core/test_arms.py"],
    "adapter": ["tests/core/test_adapter.py", "tests/core/test_policy.py", "tests/core/test_arms.py",
                "tests/core/test_bad_inputs.py", "tests/core/test_devices.py"],
    "planner": ["tests/core/test_planner.py", "tests/core/test_fast_planning.py", "tests/core/test_devices.py",
                "tests/core/test_bad_inputs.py"],
    "world_model": ["tests/core/test_world_model.py", "tests/core/test_layers.py", "tests/core/test_fast_planning.py"],
    "world_model_rest": ["tests/core/test_world_model.py", "tests/core/test_checkpoints.py"],
    "networks": ["tests/core/test_networks.py", "tests/core/test_world_model.py", "tests/core/test_layers.py",
                 "tests/core/test_fast_planning.py",
                 "tests/core/test_patch_model.py::test_an_object_token_follows_the_cells_and_the_rollout_carries_it"],
    "pretraining": ["tests/core/test_pretraining.py",
                    "tests/recipes/test_fit_dynamics.py::test_the_loss_is_what_the_predictor_rolls_out"],
    "hardware": ["tests/core/test_hardware.py"],
    "locking": ["tests/core/test_locking.py"],
    "batched": ["tests/core/test_batched.py"],
    "policy": ["tests/core/test_policy.py", "tests/core/test_batched.py"],
    "data": ["tests/core/test_data.py"],
    "evaluation": ["tests/core/test_evaluation.py", "tests/core/test_batched.py", "tests/core/test_policy.py",
                   "tests/recipes/test_evaluate.py::test_a_filmed_episode_shows_the_imagined_path_and_records_what_an_unfilmed_one_does"],
    "offline": ["tests/core/test_offline.py"],
    "patch_model": ["tests/core/test_patch_model.py"],
}
SLOW = {  # module → tests left out of its scoring: minutes a mutant under them on a 2-core CPU
    "networks": ["tests/core/test_fast_planning.py::test_bf16_planning_picks_the_fp32_first_block",
                 "tests/core/test_fast_planning.py::test_a_compiled_planner_plans_as_the_eager_one_and_follows_the_arms_updates"],
}
SCOPES = {  # module → the functions mutated (fnmatch on mutmut's names), where not the whole module
    # the world model's rollout path: what planning and adaptation call every cycle
    "world_model": ["*ǁJEPAWorldModelǁrollout__mutmut_*", "*ǁJEPAWorldModelǁ_correct_prediction__mutmut_*",
                    "*ǁJEPAWorldModelǁcorrect_action__mutmut_*", "*ǁJEPAWorldModelǁencode_action_raw__mutmut_*",
                    "*ǁJEPAWorldModelǁpredict__mutmut_*", "*x__all_equal__mutmut_*"],
}
SCOPES["world_model_rest"] = ["!" + pattern for pattern in SCOPES["world_model"]]  # its stages and checkpoints
SOURCE = {"world_model_rest": "world_model"}  # a second scoring of a module, in another scope
KILLED = {"killed", "timeout", "segfault"}


def in_scope(name: str, scope: list[str]) -> bool:
    """Whether mutant ``name`` is scored under ``scope``: it matches one of its patterns (any, if it
    has none but exclusions) and none of its ``!`` exclusions.

    Examples:
        >>> in_scope("m.xǁAǁf__mutmut_1", ["*ǁAǁ*"]), in_scope("m.xǁAǁf__mutmut_1", ["!*ǁAǁ*"]), in_scope("m.x_g__mutmut_2", [])
        (True, False, True)
    """
    keep = [p for p in scope if not p.startswith("!")]
    drop = [p[1:] for p in scope if p.startswith("!")]
    return ((not keep or any(fnmatch.fnmatch(name, p) for p in keep))
            and not any(fnmatch.fnmatch(name, p) for p in drop))


# Appended to the scratch copy's tests/conftest.py. mutmut runs the selected tests once unmutated
# in its own process before it forks a worker per mutant; a test there that renders with MuJoCo's
# EGL leaves the parent in a state its forked workers hang on, so every mutant those tests reach
# timed out and was decided, one slow fresh interpreter each. The stats run (a process of its own)
# has already shown the tests pass unmutated, so that run skips them and the parent renders nothing.
CLEAN_RUN_HOOK = """

def pytest_collection_modifyitems(items):  # mutation_scores: mutmut's unmutated run in its parent
    if os.environ.get("MUTANT_UNDER_TEST") == "":
        for item in items:
            item.add_marker(pytest.mark.skip(reason="mutmut's clean run: shown passing by its stats run"))
"""


def score(module: str, children: int, timeout_multiplier: float = 5.0, workdir: Path | None = None) -> Counter:
    """Runs mutmut on ``sandwich_rl/<module>.py`` (:data:`SOURCE`'s file for an alias) in a scratch copy;
    the outcome counts."""
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix=f"mutmut-{module}-") as scratch:
            return _score_in(Path(scratch), module, children, timeout_multiplier)
    scratch = workdir / module
    return _score_in(scratch, module, children, timeout_multiplier, keep=(scratch / "mutants").is_dir())


def _score_in(scratch: Path, module: str, children: int, timeout_multiplier: float, keep: bool = False) -> Counter:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    tests_of, module = module, SOURCE.get(module, module)  # the tests and scope are the alias's, the file its source's
    if not keep:  # a fresh copy; a kept one resumes with the mutants it has already tested
        scratch.mkdir(parents=True, exist_ok=True)
        for f in files:
            if (ROOT / f).is_file() and not f.startswith("results/"):
                (scratch / f).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / f, scratch / f)
        others = sorted(f'"{p}"' for p in files if re.fullmatch(r"sandwich_rl/\w+\.py", p)
                        and p != f"sandwich_rl/{module}.py")
        tests = ", ".join(f'"{t}"' for t in TESTS[tests_of])
        with open(scratch / "pyproject.toml", "a") as f:
            f.write(f'\n[tool.mutmut]\nsource_paths = ["sandwich_rl/"]\ndo_not_mutate = [{", ".join(others)}]\n'
                    f'pytest_add_cli_args_test_selection = [{tests}]\n'
                    f'also_copy = ["envs", "tests", "checkpoints", "recipes", "scripts", "docs"]\n'
                    f'timeout_multiplier = {timeout_multiplier}\n'
                    f'pytest_add_cli_args = {json.dumps(deselect_args(tests_of))}\n')
    for conftest in (scratch / "tests" / "conftest.py", scratch / "mutants" / "tests" / "conftest.py"):
        if conftest.is_file() and CLEAN_RUN_HOOK not in conftest.read_text():
            with open(conftest, "a") as f:
                f.write(CLEAN_RUN_HOOK)
    # One torch thread: mutmut forks each mutant's worker from a process whose OpenMP pool is
    # running, and a forked child that enters a parallel region can deadlock. Such a hang ran to
    # the time limit and counted as a kill: a mutant that survives was scored as killed.
    env = mutmut_env()
    mutmut = [sys.executable, "-m", "mutmut"]

    def run(*names: str) -> None:
        done = subprocess.run([*mutmut, "run", "--max-children", str(children), *names], cwd=scratch, env=env,
                              capture_output=True, text=True)
        if done.returncode:
            raise SystemExit(f"mutmut failed on {module}:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")

    def results() -> dict:
        return json.loads(meta.read_text())["exit_code_by_key"]

    scope = SCOPES.get(tests_of, [])
    meta = scratch / "mutants" / "sandwich_rl" / f"{module}.py.meta"
    if not meta.exists():  # collect the coverage in a process of its own (see the retry below)
        run(f"sandwich_rl.{module}.*__mutmut_1")
    # named mutants are always retested: a scoped module names only its untested ones
    names = [k for k, v in results().items() if v is None and in_scope(k, scope)]
    if names or not scope:
        run(*names)
        # Timeouts are retried once in a fresh mutmut process. The run that collects the tests'
        # coverage forks its workers after running every test in-process, threads and all (a
        # recipe's progress bar, a process pool): a worker forked while such a thread held a lock
        # (logging's, say) hung on it and timed out, whatever the mutant. That run tests only each
        # function's first mutant; a process that reuses the coverage forks cleanly, so what
        # still times out there is the mutant's doing.
        from mutmut.stats import status_by_exit_code  # mutmut's reading of its workers' exit codes

        timed_out = [k for k, v in results().items() if status_by_exit_code[v] == "timeout"]
        if timed_out:
            run(*timed_out)
    listing = subprocess.run([*mutmut, "results", "--all", "true"], cwd=scratch, env=env,
                             capture_output=True, text=True, check=True).stdout
    lines = [line.strip() for line in listing.splitlines() if "__mutmut_" in line]
    if scope:
        lines = [line for line in lines if in_scope(line.rsplit(":", 1)[0].strip(), scope)]
    outcomes = {line.rsplit(":", 1)[0].strip(): line.rsplit(":", 1)[1].strip() for line in lines}
    # A mutant that times out in mutmut's forked workers twice may still be a hang of the fork
    # itself (a worker forked after its parent rendered with MuJoCo's EGL hangs on it): its
    # tests run once more in a fresh interpreter, which decides.
    for name in [k for k, v in outcomes.items() if v == "timeout"]:
        outcomes[name] = fresh_outcome(scratch / "mutants", name, fresh_selection(tests_of), env)
    return Counter(outcomes.values())


def deselect_args(module: str) -> list[str]:
    """pytest's arguments that leave :data:`SLOW`'s tests of ``module`` out."""
    return [arg for test in SLOW.get(module, []) for arg in ("--deselect", test)]


def fresh_selection(module: str) -> list[str]:
    """The tests and pytest arguments a fresh interpreter runs for a mutant of ``module``."""
    return TESTS[module] + deselect_args(module)


def mutmut_env() -> dict:
    """The environment mutants' tests run in: one torch thread (see :func:`_score_in`), EGL for MuJoCo."""
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


SURVIVORS_FILE = "survivors.txt"  # written by --retest beside a module's scratch copy
FRESH_TIMEOUT_S = 300  # a fresh interpreter's run of a module's tests under one mutant (most modules' take under a minute)


def retest(module: str, workdir: Path) -> Counter:
    """``--retest``: a finished run's mutants that were not killed, tested again, each in a fresh
    pytest process, against the repository's tests as they are now (copied into the scratch copy).
    The killed stay killed: tests are only added. The outcome counts over every mutant of the run;
    the names of those not killed go to ``survivors.txt`` beside the scratch copy."""
    from mutmut.stats import status_by_exit_code

    mutants = workdir / module / "mutants"
    source = SOURCE.get(module, module)
    meta = mutants / "sandwich_rl" / f"{source}.py.meta"
    if not meta.exists():
        raise SystemExit(f"--retest {module}: no finished run in {workdir / module} (score it with --workdir first)")
    files = subprocess.run(["git", "ls-files", "tests"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for f in files:
        (mutants / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, mutants / f)
    env = mutmut_env()
    counts = Counter()
    scope = SCOPES.get(module, [])
    codes = {k: v for k, v in json.loads(meta.read_text())["exit_code_by_key"].items() if in_scope(k, scope)}
    survivors = []
    for name, code in tqdm(codes.items(), desc=f"retest {module}", unit="mutant", disable=None):
        status = status_by_exit_code[code]
        outcome = "killed" if status == "killed" else fresh_outcome(mutants, name, fresh_selection(module), env)
        counts[outcome] += 1
        if outcome != "killed":
            survivors.append(f"{name}: {outcome}")
    # the mutants still standing, to read one by one (``mutmut show NAME`` in the scratch copy)
    (workdir / module / SURVIVORS_FILE).write_text("".join(line + "\n" for line in survivors))
    return counts


def fresh_outcome(mutants: Path, name: str, tests: list[str], env: dict) -> str:
    """``killed``, ``survived`` or ``timeout``: the module's tests under mutant ``name`` (mutmut's
    ``MUTANT_UNDER_TEST``) in a fresh pytest process, not a forked worker."""
    try:
        done = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                              cwd=mutants, env={**env, "MUTANT_UNDER_TEST": name}, capture_output=True,
                              timeout=FRESH_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return "timeout"
    return "survived" if done.returncode == 0 else "killed"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--modules", nargs="+", default=list(TESTS), choices=list(TESTS))
    p.add_argument("--children", type=int, default=1, help="mutants tested in parallel")
    p.add_argument("--timeout-multiplier", type=float, default=5.0,
                   help="CPU time a mutant's tests get, in units of 2 x (their measured time + 1 s)")
    p.add_argument("--workdir", type=Path, help="keep the scratch copies here and resume from them")
    p.add_argument("--json", type=Path)
    p.add_argument("--retest", action="store_true",
                   help="with --workdir: test a finished run's surviving and timed-out mutants again, each in a "
                        "fresh process, against the tests as they are now (after tests were added for them)")
    args = p.parse_args(argv)
    if args.retest and args.workdir is None:
        p.error("--retest reads a finished run's scratch copy: give its --workdir")
    if subprocess.run([sys.executable, "-c", "import mutmut"], capture_output=True).returncode:
        raise SystemExit("needs mutmut: pip install mutmut")
    rows = {}
    print("| module | mutants | killed | survived | no tests | score |\n|---|---|---|---|---|---|")
    for module in args.modules:
        counts = (retest(module, args.workdir) if args.retest else
                  score(module, args.children, args.timeout_multiplier, args.workdir))
        total, killed = sum(counts.values()), sum(counts[k] for k in KILLED)
        rows[module] = {"mutants": total, "killed": killed, "survived": counts["survived"],
                        "no_tests": counts["no tests"], "score": killed / total if total else float("nan")}
        print(f"| {module} | {total} | {killed} | {counts['survived']} | {counts['no tests']} | "
              f"{100 * rows[module]['score']:.0f}% |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
