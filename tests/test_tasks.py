"""The task registry is the one list of tasks: every entry point resolves names through it."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import formation_env
from formation_env import cli
from formation_env.envs.task import EnvConfig
from formation_env.evaluation import scenario_options
from formation_env.registration import ENTRY_POINT, ENV_IDS, register_envs
from formation_env.task_registry import TASKS, TaskSpec, describe, get_task, task_names


@pytest.mark.parametrize("name", [*TASKS, "random_5"])
def test_every_task_builds_resets_and_steps(name):
    env = formation_env.parallel_env(name)
    obs, _ = env.reset(seed=0)
    obs, rew, *_ = env.step({a: np.zeros(env.action_space(a).shape) for a in env.agents})
    assert all(np.isfinite(o).all() for o in obs.values())
    spec = get_task(name)
    for key, value in spec.options.items():  # the task's defaults reach the env
        assert getattr(env.config, key) == value, key


def test_tasks_api_lists_the_registry():
    assert formation_env.tasks() == TASKS
    assert "hard_tetrahedron" in formation_env.tasks()
    assert task_names()[-1] == "random_<N>"
    row = describe("paper_tetrahedron")
    assert (row["agents"], row["planar"], row["free"], row["dims"], row["edges"]) == (4, 3, 1, 9, 6)


@pytest.mark.parametrize("bad", ["tetra", "random_1", "random_x", "", "Tetrahedron-v0"])
def test_unknown_task_lists_every_valid_name(bad):
    with pytest.raises(ValueError) as exc:
        formation_env.parallel_env(bad)
    for name in task_names():
        assert name in str(exc.value)


def test_options_override_task_defaults():
    cfg = EnvConfig.make("hard_tetrahedron", u_sat=80.0)
    assert cfg.u_sat == 80.0 and cfg.obs_noise == 0.01 and cfg.init == "random"


def test_gym_ids_are_generated_from_the_registry_and_namespaced():
    expected = {i for t in TASKS.values() for i in t.gym_ids}
    assert set(ENV_IDS) == expected
    ours = {k for k, s in gymnasium.registry.items() if s.entry_point == ENTRY_POINT}
    assert ours == expected and all(k.startswith("formation_env/") for k in ours)
    env = gymnasium.make("formation_env/HardTetrahedron-v1")
    assert env.unwrapped.task.config.u_sat == 50.0


def test_register_warns_on_a_foreign_id(monkeypatch):
    env_id = "formation_env/Triangle-v0"
    spec = gymnasium.registry.pop(env_id)
    try:
        gymnasium.register(id=env_id, entry_point="gymnasium.envs.classic_control:CartPoleEnv")
        with pytest.warns(UserWarning, match="Triangle-v0.*already registered"):
            register_envs()
    finally:
        gymnasium.registry[env_id] = spec


def test_evaluation_and_cli_resolve_names_through_the_registry(tmp_path, capsys):
    assert scenario_options("hard_tetrahedron") == ("hard_tetrahedron", {})
    with pytest.raises(ValueError, match="unknown task"):
        scenario_options("nope")
    out = tmp_path / "run.npz"
    assert cli.main(["simulate", "--task", "tetrahedron", "--t-final", "0.5", "--out",
                     str(out)]) == 0
    assert out.is_file()
    assert cli.main(["tasks"]) == 0
    text = capsys.readouterr().out
    for name in TASKS:
        assert name in text
    assert cli.main(["tasks", "--markdown"]) == 0
    assert "formation_env/HardTetrahedron-v1" in capsys.readouterr().out


def test_versions_keep_the_old_settings_reachable():
    """v2 is the current meaning of an id (the task's own substeps); v1 keeps 5 RK4 substeps,
    v0 also the first release's reward."""
    cfg = {v: gymnasium.make(f"formation_env/Tetrahedron-{v}").unwrapped.task.config
           for v in ("v2", "v1", "v0")}
    assert {v: (c.reward, c.method, c.substeps) for v, c in cfg.items()} == {
        "v2": ("bounded", "rk4", 7), "v1": ("bounded", "rk4", 5), "v0": ("quadratic", "rk4", 5)}
    assert cfg["v2"] == EnvConfig.make("tetrahedron", max_steps=600)
    assert cfg["v1"] == EnvConfig.make("tetrahedron", max_steps=600, substeps=5)
    residual = gymnasium.make("formation_env/TetrahedronResidual-v2").unwrapped.task.config
    assert (residual.action_mode, residual.substeps) == ("residual", 7)
    # the id's own substeps give way to the caller's
    assert gymnasium.make("formation_env/Tetrahedron-v1", substeps=7).unwrapped.task.config \
        .substeps == 7


@pytest.mark.parametrize("name", list(TASKS))
def test_default_substeps_follow_the_reference(name):
    """Without substeps, RK4 takes the task's entry for the reference; given substeps, another
    method or a Scenario take what they say or EnvConfig's default."""
    spec = TASKS[name]
    assert set(spec.substeps) == {"adaptive", "ida-pbc", "gradient"}
    for ref, sub in spec.substeps.items():
        assert EnvConfig.make(name, reference=ref).substeps == sub
        assert EnvConfig.make(name, reference=ref, method="rk4").substeps == sub
        assert EnvConfig.make(name, reference=ref, substeps=9).substeps == 9
        assert EnvConfig.make(name, reference=ref, method="rk5").substeps == 5
    assert EnvConfig.make(spec.make_scenario()).substeps == 5
    assert EnvConfig.make("random_12").substeps == 5


def test_substeps_belong_in_the_spec_not_the_options():
    with pytest.raises(ValueError, match="TaskSpec.substeps"):
        TaskSpec("x", "triangle", {"substeps": 3})


def test_bad_reference_or_method_is_named_not_looked_up():
    with pytest.raises(ValueError, match="reference"):
        EnvConfig.make("tetrahedron", reference="nope")
    with pytest.raises(ValueError, match="method"):
        EnvConfig.make("tetrahedron", method=["rk4"])
    with pytest.raises(ValueError, match="reference"):
        EnvConfig.make("tetrahedron", reference=["adaptive"])


def test_tasks_command_shows_the_substeps(capsys):
    """`formation-env tasks` prints each task's RK4 substeps by reference (plain and markdown)."""
    assert cli.main(["tasks"]) == 0
    out = capsys.readouterr().out
    for name, spec in TASKS.items():
        subs = "/".join(str(spec.substeps[k]) for k in ("adaptive", "ida-pbc", "gradient"))
        line = next(ln for ln in out.splitlines() if ln.startswith(name + " "))
        assert f" {subs} " in line, line
    assert cli.main(["tasks", "--markdown"]) == 0
    out = capsys.readouterr().out
    assert "| RK4 substeps (adaptive/ida-pbc/gradient) |" in out
    assert "| `tetrahedron` | 4 (3+1) | 9 | 6 | 7/5/4 |" in out
