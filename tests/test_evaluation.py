"""Tests of the evaluation harness (formation_env.evaluation and ``formation-env evaluate``).

The harness integrates M seeds as one batch; these tests check that it says what the env says
(seed by seed), that the paper's controllers succeed where they must and the zero policy fails,
and that the numbers depend on nothing but the seed set.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from formation_env import FormationGymEnv
from formation_env.cli import main
from formation_env.evaluation import (
    EVAL_SEED_START,
    METRICS,
    eval_seeds,
    evaluate,
    make_runner,
    mean_ci,
    rollout,
    scenario_options,
    wilson,
)


def test_paper_tetrahedron_adaptive_and_ida_pbc_always_succeed_zero_never():
    res = evaluate(["zero", "adaptive", "ida-pbc"], "paper_tetrahedron", n_seeds=3)
    succ = {ep.label: ep.metrics["success"] for ep in res.episodes}
    assert np.all(succ["adaptive"] == 1.0)
    assert np.all(succ["ida-pbc"] == 1.0)
    assert np.all(succ["zero"] == 0.0)
    # the free agent falls onto the planar agents without actuation
    assert all(r == "collision" for r in res.episodes[0].reason)
    ad = res.episodes[1].metrics
    assert np.all(ad["final_max"] < 1e-6) and np.all(ad["settling"] < 5.0)
    assert np.all(ad["energy"] > 0) and np.all(ad["peak_lambda"] > 0)


def test_harness_matches_gym_env_seed_by_seed():
    """Seed s of the batched harness is exactly env.reset(seed=s) + zero residual steps."""
    base, opts = scenario_options("hard_tetrahedron")
    seeds = [EVAL_SEED_START + 3, EVAL_SEED_START + 7]
    runner = make_runner("adaptive", opts)
    ep = rollout(runner, base, seeds, t_final=1.0)
    for k, s in enumerate(seeds):
        env = FormationGymEnv(base, **runner.options)
        env.reset(seed=s)
        errs = [np.abs(env.task.edge_errors(env.par._batch)[0]).max()]
        for _ in range(20):
            _, _, term, trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
            errs.append(np.abs(info["edge_errors"]).max())
        np.testing.assert_array_equal(ep.max_err[:, k], np.array(errs))
        assert ep.metrics["energy"][k] == info["effort"]


def test_evaluation_is_deterministic_for_a_seed_set():
    kw = dict(n_seeds=3, t_final=2.0, seed_start=EVAL_SEED_START + 50)
    a = evaluate(["adaptive", "gradient"], "hard_tetrahedron", **kw)
    b = evaluate(["gradient", "adaptive"], "hard_tetrahedron", **kw)
    for name in ("adaptive", "gradient"):
        ea = next(e for e in a.episodes if e.label == name)
        eb = next(e for e in b.episodes if e.label == name)
        np.testing.assert_array_equal(ea.max_err, eb.max_err)
        for m in METRICS:
            np.testing.assert_array_equal(ea.metrics[m], eb.metrics[m])
    # a different seed set gives different episodes
    c = evaluate(["adaptive"], "hard_tetrahedron", n_seeds=3, t_final=2.0)
    assert not np.array_equal(c.episodes[0].max_err, a.episodes[0].max_err)


def test_distributed_force_mode_policy_runs_at_its_own_dt():
    res = evaluate(["policy:adaptive@0.005"], "paper_tetrahedron", n_seeds=1, t_final=3.0)
    ep = res.episodes[0]
    assert ep.t.size == 601 and ep.t[-1] == pytest.approx(3.0)
    assert ep.reason == ["time_limit"] and ep.max_err[-1, 0] < 0.05


def test_statistics():
    mu, lo, hi = mean_ci(np.array([1.0, 2.0, 3.0]))
    assert mu == 2.0 and lo < 2.0 < hi and hi - mu == pytest.approx(mu - lo)
    assert mean_ci(np.full(5, 0.1 + 0.2)) == (0.1 + 0.2,) * 3
    p, lo, hi = wilson(100, 100)
    assert p == 1.0 and 0.95 < lo < 1.0 and hi == 1.0
    p, lo, hi = wilson(0, 10)
    assert p == 0.0 and lo == 0.0 and 0.2 < hi < 0.35


def test_bad_specs_and_seeds():
    with pytest.raises(ValueError, match="unknown policy spec"):
        make_runner("nonsense", {})
    with pytest.raises(ValueError, match="name must be one of"):
        make_runner("policy:nonsense", {})
    with pytest.raises(ValueError, match=r"\.json"):
        make_runner("/nonexistent/model.zip", {})
    with pytest.raises(ValueError, match=">= 1"):
        eval_seeds(0)
    assert scenario_options("hard_tetrahedron") == ("hard_tetrahedron", {})


def test_cli_evaluate_writes_tables_and_plots(tmp_path, capsys):
    md = tmp_path / "RESULTS.md"
    code = main(["evaluate", "--scenario", "tetrahedron", "--seeds", "2", "--t-final", "2",
                 "--policies", "adaptive", "zero", "--out-dir", str(tmp_path / "ev"),
                 "--markdown", str(md), "--set", "u_sat=60", "--no-progress"])
    assert code == 0
    out = capsys.readouterr().out
    text = md.read_text()
    assert "| adaptive |" in text and "| zero |" in text and "u_sat=60" in text
    assert "formation-env evaluate --scenario tetrahedron" in text and text in out
    with open(tmp_path / "ev" / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["policy"] for r in rows] == ["adaptive", "zero"]
    assert {f"{m}_{s}" for m in METRICS for s in ("mean", "lo", "hi")} <= set(rows[0])
    with open(tmp_path / "ev" / "episodes.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 4
    assert (tmp_path / "ev" / "error_vs_time.png").stat().st_size > 0
    assert (tmp_path / "ev" / "trajectories.png").stat().st_size > 0


def test_cli_evaluate_rejects_bad_arguments(capsys):
    for argv in (["--seeds", "0"], ["--policies", "adaptive", "--labels", "a", "b"],
                 ["--set", "novalue"], ["--policies", "nonsense"], ["--set", "bogus=1"]):
        with pytest.raises(SystemExit) as exc:
            main(["evaluate", "--no-plots", *argv])
        assert exc.value.code == 2
    capsys.readouterr()


def test_heavy_imports_stay_lazy():
    import subprocess
    import sys

    code = ("import sys, formation_env.evaluation, formation_env.cli; "
            "formation_env.cli.build_parser(); "
            "print([m for m in ('torch', 'stable_baselines3', 'matplotlib') if m in sys.modules])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]", res.stdout  # none of them imported


def test_settling_times_equal_the_scalar_definition():
    """evaluation.settling_times (all seeds at once) gives core.simulate.settling_time per seed:
    settled, never settled (last sample above), all-zero and NaN signals."""
    from formation_env.core.simulate import settling_time
    from formation_env.evaluation import settling_times

    rng = np.random.default_rng(0)
    t = np.arange(50) * 0.1
    for _ in range(100):
        x = rng.exponential(1, (50, 7)) * np.exp(-rng.uniform(0, 0.5, 7) * np.arange(50)[:, None])
        x[:, 0] = 0.0
        x[-1, 1] = 100.0
        x[:, 2] = np.nan
        want = np.array([settling_time(t, x[:, i], 0.02) for i in range(7)])
        np.testing.assert_array_equal(settling_times(t, x, 0.02), want)


def test_every_row_says_how_its_env_integrates(tmp_path):
    """The table and results.csv give each row's integrator (method, substeps, step): the
    analytic rows at the task's defaults per reference, a saved model at the substeps it was
    trained with, a distributed policy at its own dt; a note says when the rows differ."""
    from formation_env.envs.task import EnvConfig, FormationTask
    from formation_env.saved import save_mlp_policy
    from formation_env.task_registry import get_task

    task = FormationTask(EnvConfig.make("tetrahedron"))
    rng = np.random.default_rng(0)
    d, k = int(task.obs_total), int(np.sum(task.n_free))
    nets = {"team": [(rng.normal(0, 0.3, (d, 8)).astype(np.float32), np.zeros(8, np.float32)),
                     (rng.normal(0, 0.3, (8, k)).astype(np.float32), np.zeros(k, np.float32))]}
    save_mlp_policy(nets, tmp_path / "m", task="tetrahedron", options={"substeps": 2},
                    algo="ppo", view="centralized")
    res = evaluate(["adaptive", "gradient", str(tmp_path / "m"), "policy:adaptive@0.01"],
                   "tetrahedron", n_seeds=1, t_final=0.5)
    subs = get_task("tetrahedron").substeps
    assert [r.integrator for r in res.runners] == [
        f"rk4 x{subs['adaptive']}, h {50 / subs['adaptive']:.3g} ms",
        f"rk4 x{subs['gradient']}, h {50 / subs['gradient']:.3g} ms",
        "rk4 x2, h 25 ms", "rk4 x1, h 10 ms"]
    text = res.markdown()
    assert "| policy | integrator |" in text
    for r in res.runners:
        assert f"| {r.label} | {r.integrator} |" in text
    assert "do not all integrate alike" in text
    assert [row["integrator"] for row in res.rows()] == [r.integrator for r in res.runners]
    alike = evaluate(["adaptive"], "tetrahedron", n_seeds=1, t_final=0.5)
    assert "do not all integrate alike" not in alike.markdown()
