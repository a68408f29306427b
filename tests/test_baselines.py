"""Smoke tests of the training scripts and the residual-policy machinery.

Each script is run for a few hundred env steps with tiny networks; the saved model must load and
evaluate. The residual models must start *exactly* at the adaptive controller: a zero
deterministic action everywhere, an actor that does not move during the critic warm-up, and an
evaluation identical to the adaptive controller's.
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

from baselines import common, ppo, sac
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
    ep = rollout(make_runner(str(model_zip), opts), base, [EVAL_SEED_START], t_final=1.0)
    assert ep.t.size == 21
    assert all(np.all(np.isfinite(ep.metrics[m])) for m in METRICS)


@pytest.mark.parametrize("argv, scenario, algo", [
    (["--algo", "sac"], "paper_tetrahedron", "sac"),
    (["--algo", "td3", "--residual", "--warmup-steps", "100"], "hard_tetrahedron", "rtd3"),
    (["--algo", "sac", "--shared"], "tetrahedron", "sac_shared"),
])
def test_sac_script_smoke(argv, scenario, algo, tmp_path):
    out = sac.main([*argv, "--scenario", scenario, "--total-timesteps", "200",
                    "--runs", str(tmp_path), *SAC_TINY])
    run = out.parent
    assert run.name.startswith(f"{scenario}__{algo}__0__")
    meta = json.loads((run / "model.json").read_text())
    assert meta["algo"] == algo and meta["total_timesteps"] >= 200
    assert (run / "vecnormalize.pkl").exists() and (run / "progress.csv").exists()
    assert list(run.glob("events.out.tfevents*"))
    _evaluates(out, scenario)
    ckpt = run / "checkpoints" / "00000100"  # a checkpoint directory evaluates as it is
    assert json.loads((ckpt / "model.json").read_text())["total_timesteps"] == 100
    _evaluates(ckpt, scenario)


@pytest.mark.parametrize("argv, scenario, algo", [
    ([], "paper_tetrahedron", "ppo"),
    (["--shared"], "tetrahedron", "ppo_shared"),
    (["--residual", "--warmup-steps", "128"], "hard_tetrahedron", "rppo"),
])
def test_ppo_script_smoke(argv, scenario, algo, tmp_path):
    out = ppo.main([*argv, "--scenario", scenario, "--total-timesteps", "256", "--n-envs", "2",
                    "--runs", str(tmp_path), *PPO_TINY])
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["algo"] == algo and meta["interface"] == ("shared" if "--shared" in argv
                                                          else "centralized")
    _evaluates(out, scenario)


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
    learned = rollout(make_runner(str(out), opts), base, seeds, t_final=3.0)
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


def test_args_from_dataclass_docstrings():
    docs = common.field_docs(sac.Args)
    assert set(docs) == set(sac.Args.__dataclass_fields__)
    args = common.parse_args(sac.Args, ["--residual", "--net-arch", "8", "8",
                                        "--learning-starts", "none", "--gamma", "0.9"])
    assert args.residual and args.net_arch == [8, 8] and args.learning_starts is None
    assert args.gamma == 0.9
    assert set(common.field_docs(ppo.Args)) == set(ppo.Args.__dataclass_fields__)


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
