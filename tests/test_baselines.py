"""Smoke tests of the training scripts and the residual-policy machinery.

Each script is run for a few hundred env steps with tiny networks; the saved model must load and
evaluate (``formation-env evaluate`` on what each script saves). The residual models must start
*exactly* at the adaptive controller: a zero deterministic action everywhere, an actor that does
not move during the critic warm-up, and an evaluation identical to the adaptive controller's.
The trainers' env defaults are the task's (``--task`` or ``--env``, a registered id).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

import tyro

from baselines import common, ppo, sac
from formation_env.cli import main as cli_main
from formation_env.evaluation import (
    EVAL_SEED_START,
    METRICS,
    make_runner,
    rollout,
    scenario_options,
)

TINY = ["--net-arch", "16", "16", "--no-progress", "--max-steps", "50", "--torch-threads", "1"]
SAC_TINY = [*TINY, "--batch-size", "16", "--buffer-size", "2000", "--learning-starts", "50",
            "--checkpoint-every", "100"]
PPO_TINY = [*TINY, "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1"]


def _evaluates(model_zip: Path, scenario: str) -> None:
    base, opts = scenario_options(scenario)
    ep = rollout(make_runner(str(model_zip), opts, trust=True), base, [EVAL_SEED_START],
                 t_final=1.0)
    assert ep.t.size == 21
    assert all(np.all(np.isfinite(ep.metrics[m])) for m in METRICS)


@pytest.mark.parametrize("argv, scenario, algo", [
    (["--algo", "sac", "--task", "paper_tetrahedron"], "paper_tetrahedron", "sac"),
    (["--algo", "td3", "--env", "formation_env/HardTetrahedronResidual-v0", "--warmup-steps",
      "100", "--reward", "abs", "--obs-u-ref"], "hard_tetrahedron", "rtd3"),
    (["--algo", "sac", "--shared", "--scenario", "tetrahedron"], "tetrahedron", "sac_shared"),
])
def test_sac_script_smoke(argv, scenario, algo, tmp_path):
    out = sac.main([*argv, "--total-timesteps", "200",
                    "--runs", str(tmp_path), *SAC_TINY])
    run = out.parent
    assert run.name.startswith(f"{scenario}__{algo}__0__")
    meta = json.loads((run / "model.json").read_text())
    assert meta["algo"] == algo and meta["total_timesteps"] >= 200
    assert meta["format_version"] == 1 and meta["task"] == scenario
    assert (run / "vecnormalize.npz").exists() and (run / "progress.csv").exists()
    assert not list(run.rglob("*.pkl"))  # the statistics are arrays, checkpoints' too
    assert list(run.glob("events.out.tfevents*"))
    _evaluates(out, scenario)
    ckpt = run / "checkpoints" / "00000100"  # a checkpoint directory evaluates as it is
    assert json.loads((ckpt / "model.json").read_text())["total_timesteps"] == 100
    _evaluates(ckpt, scenario)


@pytest.mark.parametrize("argv, scenario, algo", [
    (["--task", "paper_tetrahedron"], "paper_tetrahedron", "ppo"),
    (["--shared", "--env", "formation_env/Tetrahedron-v0"], "tetrahedron", "ppo_shared"),
    (["--residual", "--warmup-steps", "128", "--task", "hard_tetrahedron", "--reward", "log"],
     "hard_tetrahedron", "rppo"),
])
def test_ppo_script_smoke(argv, scenario, algo, tmp_path):
    out = ppo.main([*argv, "--total-timesteps", "256", "--n-envs", "2",
                    "--runs", str(tmp_path), *PPO_TINY])
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["algo"] == algo and meta["view"] == ("shared" if "--shared" in argv
                                                     else "centralized")
    assert meta["env_options"]["max_steps"] == 50 and meta["task"] == scenario
    _evaluates(out, scenario)


def _cli_evaluates(run: Path, scenario: str, tmp_path: Path, capsys) -> str:
    """``formation-env evaluate --seeds 2 --t-final 1`` on a saved run directory; its table."""
    code = cli_main(["evaluate", "--scenario", scenario, "--seeds", "2", "--t-final", "1",
                     "--policies", "adaptive", str(run), "--labels", "adaptive", "learned",
                     "--no-plots", "--no-progress", "--out-dir", str(tmp_path / "ev"),
                     "--trust-pickle"])  # an SB3 model.zip, trained here
    out = capsys.readouterr().out
    assert code == 0
    row = next(line for line in out.splitlines() if line.startswith("| learned |"))
    assert "nan" not in row
    return out


def test_ppo_saves_what_evaluate_reads(tmp_path, capsys):
    """baselines/ppo.py: train 64 steps, save, evaluate the run directory from the CLI."""
    out = ppo.main(["--task", "tetrahedron", "--residual", "--total-timesteps", "64",
                    "--n-envs", "1", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1",
                    "--net-arch", "8", "--no-progress", "--runs", str(tmp_path / "runs")])
    capsys.readouterr()
    _cli_evaluates(out.parent, "tetrahedron", tmp_path, capsys)


def test_parameter_sharing_example_saves_what_evaluate_reads(tmp_path, capsys):
    """examples/parameter_sharing.py --save: train 64 steps, save, evaluate from the CLI."""
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "examples" / "parameter_sharing.py"
    spec = importlib.util.spec_from_file_location("parameter_sharing_example", path)
    example = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = example  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(example)
    res = example.main(["--total-timesteps", "64", "--n-steps", "16", "--batch-size", "32",
                        "--num-vec-envs", "1", "--max-steps", "10", "--n-epochs", "1", "--save",
                        "--runs", str(tmp_path / "runs")])
    meta = json.loads(res["model"].with_suffix(".json").read_text())
    assert meta["view"] == "shared" and meta["task"] == "tetrahedron"
    assert meta["interface"]["action_mode"] == "residual"
    capsys.readouterr()
    _cli_evaluates(res["model"].parent, "tetrahedron", tmp_path, capsys)


def test_untrained_residual_sac_is_exactly_the_adaptive_controller(tmp_path):
    """Zero-init + a warm-up longer than the run: the saved model acts exactly 0 and evaluates
    exactly like the adaptive controller (same numbers, seed by seed)."""
    import torch
    from stable_baselines3 import SAC

    out = sac.main(["--residual", "--scenario", "hard_tetrahedron", "--total-timesteps", "150",
                    "--warmup-steps", "100000", "--runs", str(tmp_path), *SAC_TINY])
    model = SAC.load(out, device="cpu")
    assert torch.count_nonzero(model.actor.mu.weight) == 0
    assert torch.count_nonzero(model.actor.mu.bias) == 0
    obs = np.random.default_rng(0).normal(size=(64, *model.observation_space.shape)) * 5.0
    action, _ = model.predict(obs.astype(np.float32), deterministic=True)
    assert np.all(action == 0.0)

    base, opts = scenario_options("hard_tetrahedron")
    seeds = [EVAL_SEED_START, EVAL_SEED_START + 1]
    learned = rollout(make_runner(str(out), opts, trust=True), base, seeds, t_final=3.0)
    adaptive = rollout(make_runner("adaptive", opts), base, seeds, t_final=3.0)
    np.testing.assert_array_equal(learned.max_err, adaptive.max_err)
    for m in METRICS:
        np.testing.assert_array_equal(learned.metrics[m], adaptive.metrics[m])


def _sac_model(scenario="hard_tetrahedron"):
    from stable_baselines3 import SAC

    env_scenario, options = common.env_options(scenario, action_mode="residual", max_steps=50)
    venv = common.make_vec_env(env_scenario, options, 1, seed=0)
    model = SAC("MlpPolicy", venv, batch_size=16, learning_starts=0, seed=0, buffer_size=1000,
                policy_kwargs=dict(net_arch=[16, 16]))
    common.zero_init_sac(model, log_std=-2.0)
    return model


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def test_actor_warmup_freezes_actor_and_then_releases_it():
    model = _sac_model()
    actor0, critic0 = _params(model.actor), _params(model.critic)
    model.learn(120, callback=common.ActorWarmup(10_000))
    assert all(np.array_equal(a, b) for a, b in zip(actor0, _params(model.actor), strict=True))
    assert not all(np.array_equal(a, b)
                   for a, b in zip(critic0, _params(model.critic), strict=True))
    model.learn(120, callback=common.ActorWarmup(0), reset_num_timesteps=False)
    assert not all(np.array_equal(a, b)
                   for a, b in zip(actor0, _params(model.actor), strict=True))


def test_zero_init_ppo_mean_action_is_zero():
    from stable_baselines3 import PPO

    env_scenario, options = common.env_options("hard_tetrahedron", action_mode="residual")
    venv = common.make_vec_env(env_scenario, options, 1, seed=0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, seed=0)
    common.zero_init_ppo(model, log_std=-2.0)
    obs = np.random.default_rng(1).normal(size=(32, *model.observation_space.shape)) * 5.0
    action, _ = model.predict(obs.astype(np.float32), deterministic=True)
    assert np.all(action == 0.0)
    assert np.allclose(model.policy.log_std.detach().numpy(), -2.0)


def test_training_seeds_stay_below_the_evaluation_seeds():
    env_scenario, options = common.env_options("paper_tetrahedron")
    with pytest.raises(ValueError, match="below"):
        common.make_vec_env(env_scenario, options, 2, seed=EVAL_SEED_START - 1)


def test_args_are_a_tyro_cli_with_a_docstring_per_field(capsys):
    args = tyro.cli(sac.Args, args=["--residual", "--net-arch", "8", "8", "--gamma", "0.9",
                                    "--no-obs-theta", "--scenario", "triangle"])
    assert args.residual and args.net_arch == [8, 8] and args.learning_starts is None
    assert args.gamma == 0.9 and args.obs_theta is False and args.obs_u_ref is None
    assert args.task == "triangle"  # --scenario is an alias of --task
    for module in (sac, ppo):
        with pytest.raises(SystemExit):
            tyro.cli(module.Args, args=["--help"])
        text = " ".join(capsys.readouterr().out.split())
        for name in module.Args.__dataclass_fields__:
            assert "--" + name.replace("_", "-") in text, name
        assert "observe the adaptive controller's damping estimate" in text
        assert "(default: the task's)" in text


@pytest.mark.parametrize("module", [ppo, sac])
def test_trainer_env_defaults_are_the_tasks(module):
    """No flag: the task's own env; --env: the id's task and options; flags say otherwise."""
    from formation_env.registration import ENV_IDS

    task, options, residual = common.trainer_env(tyro.cli(module.Args, args=[]),
                                                 module.DEFAULT_TASK)
    assert task == module.DEFAULT_TASK and options == {} and not residual
    for env_id, (name, id_options) in ENV_IDS.items():
        args = tyro.cli(module.Args, args=["--env", env_id])
        assert common.trainer_env(args, module.DEFAULT_TASK) == (
            name, id_options, id_options.get("action_mode") == "residual")
    args = tyro.cli(module.Args, args=["--env", "formation_env/TriangleResidual-v2", "--residual",
                                       "--obs-u-ref", "--no-obs-theta", "--max-steps", "300",
                                       "--reference", "gradient", "--residual-scale", "5"])
    assert common.trainer_env(args, module.DEFAULT_TASK) == (
        "triangle", {"action_mode": "residual", "obs_u_ref": True, "obs_theta": False,
                     "max_steps": 300, "reference": "gradient", "residual_scale": 5.0}, True)
    with pytest.raises(ValueError, match="--task says"):
        common.trainer_env(tyro.cli(module.Args, args=["--env", "formation_env/Triangle-v0",
                                                       "--task", "square"]), "tetrahedron")
    with pytest.raises(ValueError, match="--task: unknown task"):
        common.trainer_env(tyro.cli(module.Args, args=["--task", "nope"]), "tetrahedron")
    with pytest.raises(SystemExit):  # not a registered id: tyro lists them
        tyro.cli(module.Args, args=["--env", "formation_env/Nope-v0"])


def test_shared_trains_on_the_envs_reward(tmp_path):
    with pytest.raises(ValueError, match="--shared"):
        ppo.main(["--shared", "--reward", "abs", "--runs", str(tmp_path)])


@pytest.mark.parametrize("kind", ["abs", "log"])
def test_error_rewards(kind):
    env_scenario, options = common.env_options("tetrahedron", action_mode="residual")
    env = common.make_gym_env(env_scenario, options, reward=kind, seed=0)
    env.reset(seed=0)
    _, r, *_, info = env.step(np.zeros(env.action_space.shape, np.float32))
    e = np.abs(info["edge_errors"])
    want = e.mean() if kind == "abs" else np.log1p(e / common.LOG_REWARD_EPS).mean()
    assert r == pytest.approx(-want)
    with pytest.raises(ValueError, match="reward must be"):
        common.make_gym_env(env_scenario, options, reward="nonsense")
