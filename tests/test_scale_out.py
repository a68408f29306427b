"""Scale-out trainers: RLlib multi-agent PPO, TorchRL's PettingZooWrapper, and the runnable
snippets of docs/trainers.md.

Each test needs an optional extra and is skipped, saying which, when it is missing:
``rllib`` (Ray RLlib), ``torchrl``, ``train`` (stable-baselines3, supersuit). The RLlib tests
start one local Ray instance per test process (1 CPU, no dashboard) and run one PPO iteration of
200 env steps (~25 s, most of it Ray's start-up).
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import formation_env

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "trainers.md"

pytestmark = [
    # torchrl 0.15 warns for any PettingZoo other than the 1.24.3 it is tested with (we run 1.27)
    pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning"),
    # RLlib registers its own gymnasium id again for each algorithm it builds
    pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env:UserWarning"),
]

RLLIB_MISSING = ("ray[rllib] is not installed (optional extra: pip install 'formation-env[rllib]')")
TORCHRL_MISSING = "torchrl is not installed (optional extra: pip install 'formation-env[torchrl]')"
SB3_MISSING = "stable-baselines3/supersuit are not installed (optional extra 'train')"


def load_example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance for this module's RLlib tests (shut down afterwards)."""
    pytest.importorskip("ray.rllib", reason=RLLIB_MISSING)
    import ray

    ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True,
             log_to_driver=False)
    yield ray
    ray.shutdown()


# -- RLlib ---------------------------------------------------------------------------------------
def test_rllib_policy_mapping_groups_agents_by_kind():
    ex = load_example("rllib_multiagent")
    env = formation_env.parallel_env("tetrahedron")
    mapping = {a: ex.policy_mapping_fn(a, None) for a in env.possible_agents}
    assert mapping == {"planar_0": "planar", "planar_1": "planar", "planar_2": "planar",
                       "free_0": "free"}
    # the agents mapped to one module share its spaces (RLlib infers them from one of them)
    for module in ("planar", "free"):
        agents = [a for a, m in mapping.items() if m == module]
        assert all(env.observation_space(a) == env.observation_space(agents[0]) for a in agents)
        assert all(env.action_space(a) == env.action_space(agents[0]) for a in agents)
    assert ex.module_map(env) == mapping


@pytest.mark.parametrize("scenario", ["square", "hexagon", "random_6", "octahedron"])
def test_module_and_group_maps_split_kinds_by_observation_size(scenario):
    """One RLModule / TorchRL group has one observation space: kinds split where needed."""
    env = formation_env.parallel_env(scenario)
    for groups in (load_example("torchrl_rollout").group_by_kind(env),
                   _invert(load_example("rllib_multiagent").module_map(env))):
        assert sorted(a for agents in groups.values() for a in agents) == sorted(env.possible_agents)
        for name, agents in groups.items():
            assert name.split("_obs")[0] in ("planar", "free")
            assert all(a.startswith(name.split("_obs")[0]) for a in agents)
            assert len({env.observation_space(a).shape for a in agents}) == 1
            assert len({env.action_space(a).shape for a in agents}) == 1


def _invert(mapping: dict) -> dict:
    out: dict = {}
    for agent, module in mapping.items():
        out.setdefault(module, []).append(agent)
    return out


def test_rllib_env_wrapper_steps():
    pytest.importorskip("ray.rllib", reason=RLLIB_MISSING)
    ex = load_example("rllib_multiagent")
    env = ex.env_creator({"scenario": "tetrahedron", "action_mode": "residual", "max_steps": 3})
    obs, infos = env.reset(seed=0)
    assert set(obs) == {"planar_0", "planar_1", "planar_2", "free_0"}
    for agent, o in obs.items():
        assert env.get_observation_space(agent).contains(o)
    for k in range(3):
        actions = {a: env.get_action_space(a).sample() for a in obs}
        obs, rew, term, trunc, infos = env.step(actions)
        assert not term["__all__"]
        assert trunc["__all__"] == (k == 2)


def test_rllib_ppo_one_iteration(local_ray):
    ex = load_example("rllib_multiagent")
    result = ex.main(["--iterations", "1", "--train-batch-size", "200", "--minibatch-size", "100",
                      "--num-epochs", "1", "--max-steps", "50", "--num-env-runners", "0",
                      "--num-cpus", "1"])
    assert result["env_runners"]["num_env_steps_sampled_lifetime"] >= 200
    learners = result["learners"]
    assert {"planar", "free"} <= set(learners)  # both policies were updated
    for module in ("planar", "free"):
        assert np.isfinite(learners[module]["total_loss"])


# -- TorchRL -------------------------------------------------------------------------------------
def test_torchrl_wrapper_groups_by_kind_and_rolls_out():
    pytest.importorskip("torchrl", reason=TORCHRL_MISSING)
    import torch

    ex = load_example("torchrl_rollout")
    env = ex.make_torchrl_env("tetrahedron", seed=0, action_mode="residual", max_steps=10)
    assert env.group_map == {"planar": ["planar_0", "planar_1", "planar_2"], "free": ["free_0"]}
    assert env.observation_spec["planar", "observation"].shape == (3, 14)
    assert env.observation_spec["free", "observation"].shape == (1, 15)
    assert env.full_action_spec["planar", "action"].shape == (3, 2)
    assert env.full_action_spec["free", "action"].shape == (1, 3)
    assert env.observation_spec["state"].shape == (36,)

    torch.manual_seed(0)
    td = env.rollout(15, break_when_any_done=False)  # crosses one time-limit reset
    assert td.batch_size == (15,)
    assert td["next", "planar", "reward"].shape == (15, 3, 1)
    assert torch.isfinite(td["next", "planar", "observation"]).all()
    # team reward: every agent gets the same
    r = torch.cat([td["next", "planar", "reward"], td["next", "free", "reward"]], dim=1)
    assert torch.allclose(r, r[:, :1].expand_as(r))
    # truncation at max_steps=10, reported through the reason code (3 = time_limit)
    trunc = td["next", "truncated"].squeeze(-1)
    assert trunc[9] and not trunc[:9].any()
    assert td["next", "free", "info", "reason"][9].item() == 3
    assert td["next", "free", "info", "reason"][:9].eq(0).all()
    assert formation_env.reason_name(td["next", "free", "info", "reason"][9]) == "time_limit"
    env.close()


def test_torchrl_wrapper_matches_parallel_env():
    """Same seed and actions through TorchRL and through the ParallelEnv: same numbers."""
    pytest.importorskip("torchrl", reason=TORCHRL_MISSING)
    import torch

    ex = load_example("torchrl_rollout")
    env = ex.make_torchrl_env("tetrahedron", seed=3, action_mode="residual")
    par = formation_env.parallel_env("tetrahedron", action_mode="residual")
    obs, _ = par.reset(seed=3)
    td = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        assert np.allclose(td["planar", "observation"].numpy(),
                           np.stack([obs[f"planar_{k}"] for k in range(3)]))
        assert np.allclose(td["free", "observation"].numpy()[0], obs["free_0"])
        actions = {a: rng.uniform(-1, 1, par.action_space(a).shape).astype(np.float32)
                   for a in par.agents}
        td["planar", "action"] = torch.as_tensor(
            np.stack([actions[f"planar_{k}"] for k in range(3)]))
        td["free", "action"] = torch.as_tensor(actions["free_0"][None])
        td = env.step(td)["next"]
        obs, rew, *_ = par.step(actions)
        assert np.isclose(td["free", "reward"].item(), rew["free_0"])
    env.close()


def torchrl_env_with_defaults(task: str, **options):
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    return PettingZooWrapper(formation_env.parallel_env(task, **options), use_mask=False)


def has_equal_observations_per_kind(task: str, **options) -> bool:
    """Whether the agents of each kind (planar, free) have observations of one size: what
    TorchRL's default group map (by name prefix) needs to stack them."""
    env = formation_env.parallel_env(task, **options)
    sizes: dict[str, set] = {}
    for a in env.possible_agents:
        sizes.setdefault(a.rsplit("_", 1)[0], set()).add(env.observation_space(a).shape)
    return all(len(s) == 1 for s in sizes.values())


EVERY_TASK = [*formation_env.task_registry.TASKS, "random_10"]
NEEDS_OBS_PAD = ("square", "hexagon", "random_10")
"""The tasks whose agents of one kind have unequal degrees (docs/trainers.md names them)."""


@pytest.mark.parametrize("task", EVERY_TASK)
def test_check_env_specs_with_torchrl_defaults(task):
    """TorchRL's own checker on every registered task, with the wrapper's defaults: every info
    value is numeric and of a fixed shape (the episode end is the integer ``reason``). Where
    agents of one kind have different observation sizes (unequal degrees: square, hexagon,
    random_<N>) the default group map cannot stack them: ``obs_pad=True`` gives every agent of
    a kind one shape, and without it the check fails on the observations, not on the infos."""
    pytest.importorskip("torchrl", reason=TORCHRL_MISSING)
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import MarlGroupMapType, check_env_specs

    equal = has_equal_observations_per_kind(task)
    assert equal == (task not in NEEDS_OBS_PAD)
    opts = {} if equal else {"obs_pad": True}
    assert has_equal_observations_per_kind(task, **opts)
    env = torchrl_env_with_defaults(task, **opts)
    check_env_specs(env, seed=0)
    assert {"reason", "n_clipped", "V", "edge_errors"} <= set(
        env.observation_spec[next(iter(env.group_map)), "info"].keys())
    env.close()
    if not equal:
        with pytest.raises(RuntimeError, match="Failed to stack tensors"):
            check_env_specs(torchrl_env_with_defaults(task), seed=0)
        env = PettingZooWrapper(formation_env.parallel_env(task), use_mask=False,
                                group_map=MarlGroupMapType.ONE_GROUP_PER_AGENT)
        check_env_specs(env, seed=0)
        env.close()


def test_torchrl_defaults_with_obs_pad_roll_out_on_square():
    """The runnable example of docs/trainers.md: one "planar" group of four agents."""
    pytest.importorskip("torchrl", reason=TORCHRL_MISSING)
    env = torchrl_env_with_defaults("square", obs_pad=True, max_steps=5)
    assert env.group_map == {"planar": ["planar_0", "planar_1", "planar_2", "planar_3"]}
    td = env.rollout(4)
    assert td["planar", "observation"].shape == (4, 4, 20)
    env.close()


def test_torchrl_rollout_on_formation_with_mixed_degrees():
    pytest.importorskip("torchrl", reason=TORCHRL_MISSING)
    env = load_example("torchrl_rollout").make_torchrl_env("square", seed=0, max_steps=5)
    assert env.group_map == {"planar_obs14": ["planar_0", "planar_2"],
                             "planar_obs10": ["planar_1", "planar_3"]}
    td = env.rollout(4)
    assert td["planar_obs10", "observation"].shape == (4, 2, 10)
    env.close()


def test_torchrl_example_main():
    pytest.importorskip("torchrl", reason=TORCHRL_MISSING)
    td = load_example("torchrl_rollout").main(["--steps", "12", "--max-steps", "5"])
    assert td.batch_size == (12,)


# -- docs/trainers.md: every python snippet runs ----------------------------------------------
def doc_snippets() -> list[tuple[str, str]]:
    """(section title, code) of each ```python block of docs/trainers.md."""
    out, title = [], None
    for m in re.finditer(r"^## ([^\n]+)$|^```python\n(.*?)^```", DOCS.read_text(), re.M | re.S):
        if m.group(1):
            title = m.group(1).strip()
        else:
            out.append((title, m.group(2)))
    return out


NEEDS = {"SB3, centralized": [("stable_baselines3", SB3_MISSING)],
         "SB3 + SuperSuit, parameter sharing": [("stable_baselines3", SB3_MISSING),
                                                ("supersuit", SB3_MISSING)],
         "RLlib, multi-agent": [("ray.rllib", RLLIB_MISSING)],
         "TorchRL (and BenchMARL)": [("torchrl", TORCHRL_MISSING)]}


def test_docs_have_one_snippet_per_trainer():
    assert [t for t, _ in doc_snippets()] == list(NEEDS) == list(TRAINED)


@pytest.mark.parametrize("index", range(len(NEEDS)), ids=list(NEEDS))
def test_docs_snippet_runs(index, request):
    title, code = doc_snippets()[index]
    for module, reason in NEEDS[title]:
        pytest.importorskip(module, reason=reason)
    if title.startswith("RLlib"):
        request.getfixturevalue("local_ray")
    namespace = {"__name__": "docs_snippet"}
    exec(compile(code, f"{DOCS}:{title}", "exec"), namespace)
    assert TRAINED[title](namespace)


# what each snippet of docs/trainers.md has done when it ends: the steps it asked for, taken
TRAINED = {
    "SB3, centralized": lambda ns: ns["model"].num_timesteps >= 128,
    "SB3 + SuperSuit, parameter sharing": lambda ns: ns["model"].num_timesteps >= 256,
    "RLlib, multi-agent":
        lambda ns: ns["result"]["env_runners"]["num_env_steps_sampled_lifetime"] >= 200,
    "TorchRL (and BenchMARL)": lambda ns: tuple(ns["td"].batch_size) == (20,),
}


# -- BenchMARL (its 1.5 release needs torchrl<0.12: in practice a separate environment) ----------
def test_benchmarl_mappo_one_iteration(tmp_path):
    # benchmarl.experiment, not benchmarl: BenchMARL 1.5 installed beside torchrl 0.15 imports,
    # but its experiment module does not (torchrl.collectors.SyncDataCollector is gone)
    pytest.importorskip("benchmarl.experiment", reason="benchmarl is not installed, or not with "
                        "torchrl<0.12 (see docs/trainers.md)", exc_type=ImportError)
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    task = load_example("torchrl_rollout").benchmarl_task("tetrahedron", action_mode="residual",
                                                          max_steps=50)
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_iters, cfg.max_n_frames = 1, None
    cfg.on_policy_collected_frames_per_batch, cfg.on_policy_n_envs_per_worker = 100, 1
    cfg.on_policy_n_minibatch_iters, cfg.on_policy_minibatch_size = 1, 50
    cfg.evaluation, cfg.loggers, cfg.create_json, cfg.render = False, [], False, False
    cfg.checkpoint_interval, cfg.checkpoint_at_end = 0, False
    cfg.save_folder = str(tmp_path)
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    exp = Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
                     model_config=MlpConfig.get_from_yaml(),
                     critic_model_config=MlpConfig.get_from_yaml(), seed=0, config=cfg)
    exp.run()
    assert exp.n_iters_performed == 1
    assert exp.total_frames == 100
    assert set(exp.group_map) == {"planar", "free"}
