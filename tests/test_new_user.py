"""What a new user tripped on: a saved model's task as the default, collisions apart from
divergences, the trainer's held-out comparison kept, the help saying what the commands do, a
closed pipe, and progress bars that can be turned off."""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation_env.cli import build_parser, main
from formation_env.evaluation import evaluate

ROOT = Path(__file__).resolve().parents[1]


def mlp_run(path: Path, task: str = "tetrahedron") -> Path:
    """A saved (untrained) MLP policy of ``task``: its run directory."""
    from formation_env.envs.task import EnvConfig, FormationTask
    from formation_env.saved import save_mlp_policy

    t = FormationTask(EnvConfig.make(task))
    rng = np.random.default_rng(0)
    d, k = int(t.obs_total), int(np.sum(t.n_free))
    nets = {"team": [(rng.normal(0, 0.3, (d, 8)).astype(np.float32), np.zeros(8, np.float32)),
                     (rng.normal(0, 0.3, (8, k)).astype(np.float32), np.zeros(k, np.float32))]}
    save_mlp_policy(nets, path, task=task, algo="ppo", view="centralized")
    return path


EVAL = ["--seeds", "2", "--t-final", "1", "--no-plots", "--no-progress"]


# -- a saved model defaults to its training task ---------------------------------------------------
def test_evaluate_without_task_uses_the_saved_models_training_task(tmp_path, capsys):
    run = mlp_run(tmp_path / "run")
    assert main(["evaluate", "--policies", "zero", str(run), *EVAL,
                 "--out-dir", str(tmp_path / "out")]) == 0
    captured = capsys.readouterr()
    assert "### Evaluation on `tetrahedron`" in captured.out
    assert "--scenario tetrahedron" in captured.out  # the command it records
    assert "note" not in captured.err


def test_evaluate_on_another_task_says_so_in_one_line(tmp_path, capsys):
    run = mlp_run(tmp_path / "run")
    assert main(["evaluate", "--policies", str(run), "--task", "paper_tetrahedron", *EVAL,
                 "--out-dir", str(tmp_path / "out")]) == 0
    captured = capsys.readouterr()
    assert "### Evaluation on `paper_tetrahedron`" in captured.out
    assert captured.err == (f"formation-env evaluate: note: the saved model {run} was trained "
                            "on 'tetrahedron', evaluated on 'paper_tetrahedron'\n")


def test_models_of_different_tasks_need_a_task(tmp_path, capsys):
    from formation_env.evaluation import saved_model_task

    a, b = mlp_run(tmp_path / "a"), mlp_run(tmp_path / "b", "triangle")
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--policies", str(a), str(b), *EVAL, "--out-dir", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "trained on different tasks" in err
    assert "argument --scenario" in err
    assert saved_model_task(["zero", "sampled:adaptive"]) is None
    assert saved_model_task(["zero", str(b)]) == "triangle"


def test_models_of_different_tasks_evaluate_on_a_given_task(tmp_path, capsys):
    """With --task given, models trained on different tasks are evaluated on it (the
    mismatch was raised even then): one note per model not trained on it."""
    a, b = mlp_run(tmp_path / "a"), mlp_run(tmp_path / "b", "paper_tetrahedron")
    c = mlp_run(tmp_path / "c", "hard_tetrahedron")
    for flag in ("--task", "--scenario"):
        assert main(["evaluate", "--policies", str(a), str(b), str(c), flag, "tetrahedron",
                     *EVAL, "--out-dir", str(tmp_path / "out")]) == 0
        captured = capsys.readouterr()
        assert "### Evaluation on `tetrahedron`" in captured.out
        assert captured.err.splitlines() == [
            f"formation-env evaluate: note: the saved model {b} was trained on "
            "'paper_tetrahedron', evaluated on 'tetrahedron'",
            f"formation-env evaluate: note: the saved model {c} was trained on "
            "'hard_tetrahedron', evaluated on 'tetrahedron'"]
    assert main(["sweep", "--axis", "u_sat", "--values", "50", "--policies", str(a), str(b),
                 "--task", "tetrahedron", *EVAL, "--out-dir", str(tmp_path / "sweep")]) == 0
    assert capsys.readouterr().err.count("note:") == 1


@pytest.mark.parametrize("name", ["adaptive", "zero", "pid", "adaptive-zoh", "sampled:pid",
                                  "policy:gradient"])
def test_a_directory_named_like_a_builtin_spec_is_not_a_saved_model(name, tmp_path, capsys,
                                                                    monkeypatch):
    """``is_saved_model_spec`` took any directory for a saved model: a directory ``adaptive``
    in the working directory (say, results of an earlier run) broke ``--policies adaptive``."""
    from formation_env.evaluation import is_saved_model_spec, saved_model_task

    monkeypatch.chdir(tmp_path)
    (tmp_path / name).mkdir()
    assert not is_saved_model_spec(name)
    assert saved_model_task([name]) is None
    assert main(["evaluate", "--policies", name, *EVAL, "--out-dir", str(tmp_path / "out")]) == 0
    assert "### Evaluation on `paper_tetrahedron`" in capsys.readouterr().out
    assert is_saved_model_spec(str(mlp_run(tmp_path / "run")))


def test_sweep_and_replay_default_to_the_saved_models_task(tmp_path, capsys):
    run = mlp_run(tmp_path / "run", "triangle")
    assert main(["sweep", "--axis", "u_sat", "--values", "50", "--policies", str(run),
                 *EVAL, "--out-dir", str(tmp_path / "sweep")]) == 0
    assert "sweep --task triangle" in capsys.readouterr().out
    assert main(["replay", "--policy", str(run), "--t-final", "1",
                 "--out", str(tmp_path / "ep.html")]) == 0
    assert capsys.readouterr().out.startswith("triangle / ppo / seed 10000")


def test_defaults_are_in_the_help():
    sub = build_parser()._subparsers._group_actions[0].choices
    assert "saved models among --policies, else paper_tetrahedron" in " ".join(
        sub["evaluate"].format_help().split())
    assert "saved models among --policies, else hard_tetrahedron" in " ".join(
        sub["sweep"].format_help().split())


# -- collisions and divergences apart ---------------------------------------------------------------
def test_divergences_are_not_collisions(tmp_path):
    """``paper`` damping (R = c diag(v), not passive) without control escapes: every episode
    ends non-finite; without the paper's damping the free agent falls onto the planar ones."""
    res = evaluate(["zero"], "paper_tetrahedron", n_seeds=3, options={"damping": "paper"})
    assert res.episodes[0].reason == ["non_finite"] * 3
    assert (res.summaries[0]["collisions"], res.summaries[0]["diverged"]) == (0, 3)
    fell = evaluate(["zero"], "paper_tetrahedron", n_seeds=3).summaries[0]
    assert (fell["collisions"], fell["diverged"]) == (3, 0)

    md = res.markdown()
    assert "| settled | collisions | diverged |" in md
    assert re.search(r"^\| zero \|.*\| 0/3 \| 0 \| 3 \|$", md, re.M), md
    res.write(tmp_path, plots=False)
    with open(tmp_path / "results.csv") as fh:
        row = next(csv.DictReader(fh))
    assert (row["collisions"], row["diverged"]) == ("0", "3")


def test_sweep_reports_divergences_apart(tmp_path, capsys):
    assert main(["sweep", "--task", "paper_tetrahedron", "--axis", "u_sat", "--values", "50",
                 "--policies", "zero", "--set", "damping=\"paper\"", *EVAL,
                 "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"collisions\s+diverged", out)
    with open(tmp_path / "sweep.csv") as fh:
        row = next(csv.DictReader(fh))
    assert (row["collisions"], row["diverged"]) == ("0", "2")


# -- help that says what the commands print ---------------------------------------------------------
def test_evaluate_help_lists_every_policy_spec():
    sub = build_parser()._subparsers._group_actions[0].choices
    text = " ".join(sub["evaluate"].format_help().split())
    for spec in ("zero", "adaptive", "ida-pbc", "gradient", "sampled:<name>",
                 "policy:<name>[@<dt>]", "module:function"):
        assert spec in text, spec


def test_help_and_the_spec_error_list_every_registered_analytic_name(capsys):
    """The help and the unknown-spec error listed adaptive, ida-pbc, gradient only (not pid,
    adaptive-zoh) and the error left out sampled:<name>."""
    from formation_env.evaluation import ANALYTIC, make_runner

    assert {"pid", "adaptive-zoh"} <= set(ANALYTIC)
    sub = build_parser()._subparsers._group_actions[0].choices
    names = ", ".join(ANALYTIC)
    packed = names.replace(" ", "")  # argparse wraps lines at spaces and after hyphens
    evaluate_help = "".join(sub["evaluate"].format_help().split())
    assert evaluate_help.count(packed) >= 3, evaluate_help  # description, --policies twice
    for cmd in ("sweep", "replay"):
        assert packed in "".join(sub[cmd].format_help().split()), cmd
    with pytest.raises(ValueError) as exc:
        make_runner("nonsense", {})
    assert names in str(exc.value) and "sampled:<name>" in str(exc.value)


def test_tasks_help_promises_only_what_it_prints(capsys):
    parser = build_parser()
    summary = " ".join(parser.format_help().split())
    line = re.search(r"tasks (list the registered tasks[^)]*\))", summary).group(1)
    assert "Gymnasium" not in line
    assert main(["tasks"]) == 0
    plain = capsys.readouterr().out
    assert "formation_env/" not in plain  # no ids without --markdown
    for column in ("task", "agents", "dims", "edges", "substeps", "options"):
        assert column in plain.splitlines()[0]
    assert main(["tasks", "--markdown"]) == 0
    assert "`formation_env/PaperTetrahedron-v2`" in capsys.readouterr().out


def test_tasks_into_a_closed_pipe_ends_quietly():
    """``formation-env tasks --markdown | head``: the reader is gone before the table is
    written; the command stops with status 128 + SIGPIPE and writes nothing to stderr."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "formation_env", "tasks", "--markdown"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, env=env)
    p.stdout.close()  # before the interpreter has started: every write finds no reader
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141, err
    assert err == ""


# -- the trainer keeps its held-out comparison ------------------------------------------------------
def test_vec_ppo_writes_the_heldout_comparison_to_its_run_directory(tmp_path):
    from baselines import vec_ppo

    summary = vec_ppo.main(vec_ppo.Args(
        task="triangle", runs=str(tmp_path / "runs"), total_timesteps=256, num_envs=4,
        num_steps=32, eval_every=10**6, val_seeds=0, eval_seeds=2, compare=("zero",),
        hyperparams="none", progress=False))
    heldout = Path(summary["run_dir"]) / "heldout"
    assert summary["eval"]["results_dir"] == str(heldout)
    assert sorted(f.name for f in heldout.iterdir()) == ["episodes.csv", "results.csv",
                                                         "results.md"]
    assert "| decentralized PPO |" in (heldout / "results.md").read_text()
    assert "diverged" in summary["eval"]


def test_default_outputs_are_ignored_by_git():
    """evaluate's and sweep's default --out-dir (results/...) and the trainers' runs/ are
    never committed by accident."""
    sub = build_parser()._subparsers._group_actions[0].choices
    defaults = [sub[c].get_default("out_dir") for c in ("evaluate", "sweep")]
    assert all(str(d).startswith("results") for d in defaults)
    from baselines import vec_ppo

    for path in [*(d / "results.md" for d in defaults), Path(vec_ppo.Args().runs) / "x" / "a"]:
        r = subprocess.run(["git", "check-ignore", "-q", str(path)], cwd=ROOT)
        assert r.returncode == 0, f"{path} is not ignored by .gitignore"


# -- progress ---------------------------------------------------------------------------------------
def test_progress_bars_on_stderr_and_no_progress(tmp_path, capsys):
    assert main(["evaluate", "--policies", "zero", "policy:ida-pbc", "--seeds", "2",
                 "--t-final", "1", "--no-plots", "--progress", "--out-dir", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "policies" in err and "step" in err  # the bar over policies and the rollout's
    assert main(["evaluate", "--policies", "zero", "policy:ida-pbc", "--seeds", "2",
                 "--t-final", "1", "--no-plots", "--no-progress", "--out-dir", str(tmp_path)]) == 0
    assert capsys.readouterr().err == ""


def test_no_bar_without_tqdm_or_a_terminal(monkeypatch):
    import argparse

    from baselines.common import show_progress
    from formation_env.cli import want_progress

    assert not show_progress(True)  # stderr is not a terminal under pytest
    monkeypatch.setitem(sys.modules, "tqdm", None)  # tqdm not installed
    args = argparse.Namespace(progress=None, parser=build_parser())
    assert want_progress(args) is False
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert not show_progress(True)
