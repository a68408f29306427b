"""The PPO trainer on the batched env (baselines/vec_ppo.py): smoke runs of every variant, its
episode logging against plain rollouts, its hyperparameter files, and its saved models through
the package's format."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from baselines import vec_ppo
from formation_env.envs.task import EnvConfig, FormationTask
from formation_env.envs.vector import FormationVectorEnv
from formation_env.evaluation import plan_evaluation, run_plan
from formation_env.saved import load_policy, mlp_act

ROOT = Path(__file__).resolve().parent.parent
TINY = dict(total_timesteps=1024, num_envs=4, num_steps=64, eval_every=512, val_seeds=2,
            eval_seeds=3, compare=("zero",), hyperparams="none")


@pytest.mark.parametrize("view, residual, env_kwargs", [
    ("grouped", False, {}),
    ("centralized", False, {}),
    ("grouped", True, {"reference_input": "measured"}),
])
def test_trainer_smoke_saves_a_policy_that_evaluates_the_same(tmp_path, view, residual,
                                                               env_kwargs):
    summary = vec_ppo.main(vec_ppo.Args(task="tetrahedron", view=view, residual=residual,
                                        env_kwargs=env_kwargs, runs=str(tmp_path),
                                        results_dir=str(tmp_path / "results"),
                                        **{**TINY, "max_grad_norm": 0.5}))
    run = Path(summary["run_dir"])
    table = (tmp_path / "results" / "results.md").read_text()  # what make baselines-quick writes
    assert "| zero |" in table and (tmp_path / "results" / "results.csv").is_file()
    # the analytic rows integrate as the trained policy does
    assert len({r["integrator"] for r in csv.DictReader(open(tmp_path / "results" /
                                                             "results.csv"))}) == 1
    assert "do not all integrate alike" not in table
    progress = list(csv.DictReader(open(run / "progress.csv")))
    curve = list(csv.DictReader(open(run / "curve.csv")))
    assert int(curve[0]["env_steps"]) == 0 and int(curve[-1]["env_steps"]) == 1024
    assert all(0.0 <= float(r["val_success"]) <= 1.0 for r in curve)
    assert not progress or int(progress[-1]["env_steps"]) <= 1024
    assert summary["env_steps"] == 1024 and summary["env_steps_per_s"] > 0
    # the saved policy: the package's format, loaded and evaluated on its own
    policy = load_policy(run)
    assert policy.backend == "mlp" and policy.view == view
    assert policy.interface["action_mode"] == ("residual" if residual else "force")
    if residual:
        assert policy.interface["reference_input"] == "measured"
    res = run_plan(plan_evaluation([str(run)], "tetrahedron", n_seeds=3))
    again = res.summaries[0]
    for m in ("success", "final_max", "return", "energy"):
        assert again[m] == pytest.approx(summary["eval"][m], rel=1e-12, abs=1e-12)


def test_residual_starts_at_its_base(tmp_path):
    """Zero-initialised mean: before any update the deterministic residual policy is the
    adaptive controller on the same information (its first curve point equals sampled:adaptive
    on the validation seeds)."""
    summary = vec_ppo.main(vec_ppo.Args(task="tetrahedron", residual=True,
                                        env_kwargs={"reference_input": "measured"},
                                        runs=str(tmp_path), **{**TINY, "eval_seeds": 0}))
    first = next(csv.DictReader(open(Path(summary["run_dir"]) / "curve.csv")))
    seeds = list(range(vec_ppo.VAL_SEED_START, vec_ppo.VAL_SEED_START + TINY["val_seeds"]))
    base = run_plan(plan_evaluation(["sampled:adaptive"], "tetrahedron", n_seeds=len(seeds),
                                    seed_start=seeds[0]))
    want = base.episodes[0].metrics
    assert float(first["val_success"]) == pytest.approx(want["success"].mean(), abs=1e-4)
    assert float(first["val_final_max"]) == pytest.approx(want["final_max"].mean(), rel=1e-4)


def _random_team_mlp(task, rng):
    d, k = int(task.obs_total), int(np.sum(task.n_free))
    return {"team": [(rng.normal(0, 0.3, (d, 16)).astype(np.float32), np.zeros(16, np.float32)),
                     (rng.normal(0, 1.0, (16, k)).astype(np.float32), np.zeros(k, np.float32))]}


def test_logged_episodes_equal_plain_rollouts():
    """EpisodeLog on the SAME_STEP vector env reports, per finished episode, what a plain
    single-env rollout of the same deterministic policy and seeds gives: return, length, final
    max error, reason (episodes ending by time limit and by collision)."""
    from formation_env import parallel_env

    opts = dict(max_steps=30, collision_dist=1.0)  # short episodes; some end by collision
    task = FormationTask(EnvConfig.make("tetrahedron", **opts))
    nets = _random_team_mlp(task, np.random.default_rng(0))
    nb, seed, n_steps = 3, 40, 75

    def split(flat):
        return [flat[:, o:o + d] for o, d in zip(task.obs_off, task.obs_dims, strict=True)]

    env = FormationVectorEnv(nb, "tetrahedron", view="centralized", autoreset_mode="SameStep",
                             **opts)
    obs, _ = env.reset(seed=seed)
    log, per_env = vec_ppo.EpisodeLog(nb), [[] for _ in range(nb)]
    for _ in range(n_steps):
        a = mlp_act("centralized", nets, task, split(obs))
        act = np.concatenate([a[:, i, :int(task.n_free[i])] for i in range(task.n_agents)], 1)
        obs, r, term, trunc, info = env.step(act.astype(np.float32))
        before = len(log.done)
        log.step(r, term, trunc, info)
        for j, b in enumerate(np.flatnonzero(term | trunc)):
            per_env[b].append(log.done[before + j])
    assert sum(map(len, per_env)) >= nb * 2
    reasons = set()
    for b in range(nb):
        single = parallel_env("tetrahedron", **opts)
        o, _ = single.reset(seed=seed + b)
        for logged in per_env[b]:
            ret, length = 0.0, 0
            while True:
                a = mlp_act("centralized", nets, task,
                            [o[nm][None].astype(np.float32) for nm in task.names])
                o, rew, term, trunc, inf = single.step(
                    {nm: a[0, i, :int(task.n_free[i])].astype(np.float32)
                     for i, nm in enumerate(task.names)})
                ret += float(np.mean([rew[nm] for nm in task.names]))
                length += 1
                if any(term.values()) or any(trunc.values()):
                    break
            i0 = inf[task.names[0]]
            err = max(float(np.abs(inf[nm]["edge_errors"]).max()) for nm in task.names)
            assert logged[0] == pytest.approx(ret, rel=1e-6)
            assert logged[1] == length
            assert logged[2] == pytest.approx(err, rel=1e-6)
            assert logged[3] == i0["reason"]
            reasons.add(i0["reason"])
            o, _ = single.reset()
    assert reasons >= {1, 3}  # both collisions and time limits were compared


def test_hyperparameter_files(tmp_path):
    for algo in ("ippo", "ppo"):
        hp, env_kwargs, used = vec_ppo.hyperparameters(vec_ppo.Args(), "formation_env/"
                                                       "Tetrahedron-v1", algo)
        assert used.endswith(f"{algo}.yml:formation_env/Tetrahedron-v1")
        assert hp["lr_schedule"] == "linear" and hp["total_timesteps"] >= 10**6
        assert isinstance(hp["net_arch"], tuple) and env_kwargs == {}
        # the v2 ids (each task's own substeps) take the hyperparameters found on v1
        for name in ("Tetrahedron", "DigitalTetrahedron", "TetrahedronResidual",
                     "DigitalTetrahedronResidual"):
            v1 = vec_ppo.hyperparameters(vec_ppo.Args(), f"formation_env/{name}-v1", algo)
            v2 = vec_ppo.hyperparameters(vec_ppo.Args(), f"formation_env/{name}-v2", algo)
            assert v2[:2] == v1[:2] and (v1[2] is None) == (v2[2] is None)
    hp, env_kwargs, _ = vec_ppo.hyperparameters(
        vec_ppo.Args(num_envs=8, learning_rate=1e-3), "formation_env/TetrahedronResidual-v1",
        "ippo")
    assert hp["num_envs"] == 8 and hp["learning_rate"] == 1e-3  # flags override the file
    assert hp["lr_schedule"] == "constant" and env_kwargs == {"residual_scale": 100.0}
    bad = tmp_path / "bad.yml"
    bad.write_text("formation_env/Tetrahedron-v1:\n  n_envz: 4\n")
    with pytest.raises(ValueError, match="unknown hyperparameter 'n_envz'"):
        vec_ppo.hyperparameters(vec_ppo.Args(hyperparams=str(bad)),
                                "formation_env/Tetrahedron-v1", "ippo")
    bad.write_text("formation_env/Tetrahedron-v1:\n  policy_kwargs: 'dict(activation_fn=1)'\n")
    with pytest.raises(ValueError, match="activation_fn"):
        vec_ppo.hyperparameters(vec_ppo.Args(hyperparams=str(bad)),
                                "formation_env/Tetrahedron-v1", "ippo")
    with pytest.raises(ValueError, match="no such file"):
        vec_ppo.hyperparameters(vec_ppo.Args(hyperparams=str(tmp_path / "nope.yml")), "x", "ippo")


@pytest.mark.parametrize("argv, words", [
    (["--task", "nope"], ["--task", "'nope'"]),
    (["--env-kwargs", "dt", "-1"], ["--env-kwargs", "dt"]),
    (["--hyperparams", "/nonexistent.yml"], ["--hyperparams", "no such file"]),
])
def test_trainer_bad_input_is_one_line(tmp_path, argv, words):
    p = subprocess.run([sys.executable, "-m", "baselines.vec_ppo", *argv,
                        "--runs", str(tmp_path)], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert all(w in p.stderr for w in words), p.stderr
    assert not list(tmp_path.iterdir())  # checked before any work


@pytest.mark.parametrize("script", ["vec_ppo", "dagger", "quick", "ppo", "sac", "suite", "report"])
def test_a_script_run_as_a_file_says_how_to_run_it(script):
    """The scripts import the baselines package: run as a file, each says so in one line."""
    p = subprocess.run([sys.executable, str(ROOT / "baselines" / f"{script}.py"), "--help"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert p.stderr.strip() == ("run it as a module, from the repository root: "
                                f"python -m baselines.{script}")


def test_summary_and_model_json_record_the_run(tmp_path):
    summary = vec_ppo.main(vec_ppo.Args(task="triangle", runs=str(tmp_path),
                                        **{**TINY, "eval_seeds": 0, "val_seeds": 0}))
    run = Path(summary["run_dir"])
    meta = json.loads((run / "model.json").read_text())
    assert meta["format_version"] == 2 and meta["backend"] == "mlp"
    assert meta["extra"]["hyperparameters"]["total_timesteps"] == 1024
    assert json.loads((run / "summary.json").read_text())["env_steps"] == 1024
    assert list(csv.reader(open(run / "curve.csv")))[1:] == []  # no validation seeds: no points


def test_report_aggregates_training_seeds(tmp_path):
    """baselines/report.py on two tiny training seeds: every analytic row and the learned row
    (interval over training seeds), the per-run csv, the learning curves."""
    from baselines import report

    pytest.importorskip("rliable")
    for seed in (0, 1):
        vec_ppo.main(vec_ppo.Args(task="tetrahedron", seed=seed,
                                  runs=str(tmp_path / "runs" / "tetrahedron" / "ippo"),
                                  **{**TINY, "eval_seeds": 0}))
    md = report.main(report.Args(runs=str(tmp_path / "runs"), out_dir=str(tmp_path / "out"),
                                 regimes=("tetrahedron",), configs=("ippo",), eval_seeds=3))
    text = md.read_text()
    for row in ("| zero |", "| adaptive (sampled) |", "| adaptive | privileged",
                "| decentralized PPO | agents' observations"):
        assert row in text
    runs = list(csv.DictReader(open(tmp_path / "out" / "runs.csv")))
    assert sorted(int(r["seed"]) for r in runs) == [0, 1]
    assert (tmp_path / "out" / "curves_tetrahedron.png").stat().st_size > 10_000
    per_seed = np.array([float(r["success"]) for r in runs])
    rows = {r["policy"]: r for r in csv.DictReader(open(tmp_path / "out" / "results.csv"))}
    assert float(rows["decentralized PPO"]["success_mean"]) == pytest.approx(per_seed.mean())
    # every row says how its env integrates; the learned runs agree on theirs (model.json), so
    # the analytic rows are evaluated with it too: every row integrates alike
    from formation_env.saved import load_policy

    trained = load_policy(next((tmp_path / "runs").rglob("model.json")).parent).interface
    ppo = rows["decentralized PPO"]["integrator"]
    assert ppo == (f"{trained['method']} x{trained['substeps']}, "
                   f"h {1e3 * trained['dt'] / trained['substeps']:.3g} ms")
    assert {r["integrator"] for r in rows.values()} == {ppo}
    line = next(x for x in text.splitlines() if x.startswith("Integrators"))
    assert line.startswith(f"Integrators (method x substeps per control period, step h): {ppo}: ")
    assert "not the same" not in line


def test_trained_integrator_is_what_every_saved_model_agrees_on(tmp_path):
    """trained_integrator: the (method, substeps, dt) every model.json records when they agree,
    else nothing (the analytic rows keep the task's defaults)."""
    from formation_env.evaluation import trained_integrator
    from formation_env.saved import save_mlp_policy

    task = FormationTask(EnvConfig.make("tetrahedron"))
    nets = _random_team_mlp(task, np.random.default_rng(2))
    for i, subs in enumerate((5, 5, 3)):
        save_mlp_policy(nets, tmp_path / str(i), task="tetrahedron", options={"substeps": subs},
                        algo="ppo", view="centralized")
    dirs = [tmp_path / str(i) for i in range(3)]
    assert trained_integrator(dirs[:2]) == {"method": "rk4", "substeps": 5, "dt": 0.05}
    assert trained_integrator(dirs) == {}
    assert trained_integrator([]) == {}


def test_report_helpers():
    from baselines import report

    pytest.importorskip("rliable")
    mu, lo, hi = report.interval(np.array([0.8, 0.9, 1.0]))
    assert mu == pytest.approx(0.9) and 0.8 <= lo <= mu <= hi <= 1.0
    assert report.interval(np.array([0.5, 0.5])) == (0.5, 0.5, 0.5)
    curve = {"env_steps": np.array([0, 10, 20, 30]), "wall_s": np.array([0.0, 1.0, 2.0, 3.0]),
             "val_success": np.array([0.0, 0.5, 0.91, 0.8])}
    assert report.time_to_threshold(curve) == (20.0, 2.0)
    curve["val_success"] = np.zeros(4)
    assert all(np.isnan(report.time_to_threshold(curve)))


def test_mlp_policy_format_errors_name_the_file(tmp_path):
    """save_mlp_policy checks the networks against the task; a corrupt npz or a model.json that
    disagrees with its weights is a ValueError naming the file."""
    from formation_env.saved import save_mlp_policy

    task = FormationTask(EnvConfig.make("tetrahedron"))
    nets = _random_team_mlp(task, np.random.default_rng(1))
    path = save_mlp_policy(nets, tmp_path / "ok", task="tetrahedron", algo="ppo",
                           view="centralized")
    policy = load_policy(tmp_path / "ok")
    obs = np.zeros((2, task.obs_total), np.float32)
    np.testing.assert_array_equal(policy.act(obs), policy.predict(obs))
    assert policy.act(obs).shape == (2, int(np.sum(task.n_free)))
    with pytest.raises(ValueError, match="do not fit the grouped view"):
        save_mlp_policy(nets, tmp_path / "bad", task="tetrahedron", algo="ppo", view="grouped")
    with pytest.raises(ValueError, match="do not chain"):
        save_mlp_policy({"team": [nets["team"][1], nets["team"][0]]}, tmp_path / "bad",
                        task="tetrahedron", algo="ppo", view="centralized")
    assert not (tmp_path / "bad").exists()
    path.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="policy.npz: cannot load it"):
        load_policy(tmp_path / "ok").load()
    meta = json.loads((tmp_path / "ok" / "model.json").read_text())
    meta["networks"]["team"]["layers"] = 0
    (tmp_path / "ok" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="model.json: key 'networks'"):
        load_policy(tmp_path / "ok")


def test_minibatches_of_one_sample_train_finite_weights(tmp_path):
    """A minibatch of one sample (its advantage has no std) is not normalised: the update stays
    finite (it used to make every weight NaN)."""
    summary = vec_ppo.main(vec_ppo.Args(task="tetrahedron", runs=str(tmp_path),
                                        **{**TINY, "total_timesteps": 32, "num_envs": 2,
                                           "num_steps": 4, "batch_size": 1, "eval_seeds": 0,
                                           "val_seeds": 0}))
    with np.load(Path(summary["run_dir"]) / "policy.npz") as weights:
        assert weights.files and all(np.isfinite(weights[k]).all() for k in weights.files)
