"""DAgger (baselines/dagger.py), PPO fine-tuning from a saved policy (vec_ppo --init-from) and the
quick benchmark (baselines/quick.py): tiny runs, the student's input, the teacher's labels."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from baselines import dagger, quick, vec_ppo
from formation_env.envs.task import EnvConfig, FormationTask
from formation_env.envs.vector import FormationVectorEnv
from formation_env.saved import load_policy, mlp_forward

TINY = dict(num_envs=4, rounds=2, steps_per_round=64, fit_steps=5, batch_size=64, val_seeds=2,
            eval_seeds=0)


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    return dagger.main(dagger.Args(task="tetrahedron", runs=str(root), **TINY))


def test_student_sees_the_force_mode_observation_less_nothing():
    teacher = FormationVectorEnv(2, "tetrahedron", view="grouped", action_mode="residual",
                                 reference="pid", reference_input="measured", obs_u_ref=True)
    plain = FormationTask(EnvConfig.make("tetrahedron"))
    cols = dagger._student_columns(teacher.task, plain.layout)
    student = FormationVectorEnv(2, "tetrahedron", view="grouped")
    o_t, _ = teacher.reset(seed=3)
    o_s, _ = student.reset(seed=3)
    for k in teacher.groups:
        assert cols[k].size == o_s[k].shape[-1]
        np.testing.assert_array_equal(o_t[k][..., cols[k]], o_s[k])


def test_run_saves_a_policy_that_evaluate_loads_and_labels_the_teacher(dagger_run):
    run = Path(dagger_run["run_dir"])
    curve = list(csv.DictReader(open(run / "curve.csv")))
    assert [int(r["round"]) for r in curve] == [0, 1]
    assert [float(r["beta"]) for r in curve] == [1.0, 0.5]
    assert int(curve[-1]["env_steps"]) == dagger_run["env_steps"] == 2 * 64
    assert all(0.0 <= float(r["val_success"]) <= 1.0 for r in curve)
    policy = load_policy(run)
    assert policy.backend == "mlp" and policy.view == "grouped" and policy.algo == "dagger"
    assert policy.interface["action_mode"] == "force"
    assert policy.meta["extra"]["teacher_input"] == "measured"
    assert not dagger_run["privileged_teacher"] and "privileged" not in dagger_run["label"]


def test_the_saved_networks_are_the_best_validation_round(dagger_run):
    """The saved policy is the round with the best validation success (then final error): its
    validation row is reproduced by evaluating the saved policy on the same seeds."""
    from formation_env.evaluation import rollout

    run = Path(dagger_run["run_dir"])
    curve = list(csv.DictReader(open(run / "curve.csv")))
    kept = dagger_run["kept_round"]
    key = [(float(r["val_success"]), -float(r["val_final_max"])) for r in curve]
    assert key[kept] == max(key)
    policy = load_policy(run)
    runner = dagger.NetRunner("x", "grouped", {k: v for k, v in policy.env_options.items()
                                               if k != "max_steps"}, policy.model)
    ep = rollout(runner, "tetrahedron", list(range(dagger.VAL_SEED_START,
                                                   dagger.VAL_SEED_START + 2)), 30.0)
    assert float(ep.metrics["final_max"].mean()) == pytest.approx(
        float(curve[kept]["val_final_max"]), rel=1e-4)


def test_privileged_teacher_is_labelled_so(tmp_path):
    s = dagger.main(dagger.Args(task="tetrahedron", teacher="adaptive", teacher_input="true",
                                runs=str(tmp_path), **{**TINY, "rounds": 1, "val_seeds": 0}))
    assert s["privileged_teacher"] and "privileged" in s["label"]


def test_labels_are_the_teachers_force_in_the_states_visited():
    """In the teacher's env a zero residual applies u_ref: the u_ref block of an observation is
    the force the next period applies (the env's own ``u`` info)."""
    import formation_env

    env = formation_env.parallel_env("tetrahedron", action_mode="residual", reference="pid",
                                     reference_input="measured", obs_u_ref=True)
    obs, _ = env.reset(seed=0)
    task = env.task
    for _ in range(3):
        nxt, _, _, _, info = env.step({a: np.zeros(env.action_space(a).shape, np.float32)
                                       for a in env.agents})
        for i, a in enumerate(env.agents):
            blk = task.layout.find(i, "u_ref")
            np.testing.assert_allclose(obs[a][blk.offset:blk.stop],
                                       np.asarray(info[a]["u"])[:blk.size], rtol=1e-6, atol=1e-4)
        obs = nxt


def test_bad_arguments_name_the_flag(tmp_path):
    with pytest.raises(ValueError, match="--teacher"):
        dagger.main(dagger.Args(teacher="nope", runs=str(tmp_path)))
    with pytest.raises(ValueError, match="--fit-steps"):
        dagger.main(dagger.Args(fit_steps=0, runs=str(tmp_path)))
    with pytest.raises(ValueError, match="--beta-decay"):
        dagger.main(dagger.Args(beta_decay=1.5, runs=str(tmp_path)))


def test_ppo_fine_tuning_starts_from_the_saved_networks(dagger_run, tmp_path):
    saved = load_policy(dagger_run["run_dir"])
    env = FormationVectorEnv(3, "tetrahedron", view="grouped")
    agents = {k: vec_ppo.make_agent(env.single_observation_space[k].shape[1],
                                    env.single_action_space[k].shape[1], (128, 128), -2.0)
              for k in env.groups}
    vec_ppo.load_actors(agents, dagger_run["run_dir"], env.task, "grouped", residual=False)
    obs, _ = env.reset(seed=1)
    import torch

    for k in env.groups:
        with torch.no_grad():
            got = agents[k].actor(torch.as_tensor(obs[k])).numpy()
        np.testing.assert_allclose(got, mlp_forward(saved.model[k], obs[k]), rtol=1e-5,
                                   atol=1e-6)
    with pytest.raises(ValueError, match="--init-from"):
        vec_ppo.load_actors(agents, dagger_run["run_dir"], env.task, "grouped", residual=True)
    small = {k: vec_ppo.make_agent(env.single_observation_space[k].shape[1],
                                   env.single_action_space[k].shape[1], (16,), -2.0)
             for k in env.groups}
    with pytest.raises(ValueError, match="--net-arch"):
        vec_ppo.load_actors(small, dagger_run["run_dir"], env.task, "grouped", residual=False)


def test_quick_reports_time_to_target_and_every_row(tmp_path):
    quick.main(quick.Args(seeds=(0,), rippo_steps=512, eval_every=256, dagger_rounds=1,
                          val_seeds=2, eval_seeds=2, runs=str(tmp_path / "runs"),
                          out_dir=str(tmp_path / "out")))
    times = list(csv.DictReader(open(tmp_path / "out" / "time_to_target.csv")))
    assert {r["learner"] for r in times} == {"rippo", "dagger"}
    by = {r["learner"]: r for r in times}  # residual PPO's curve starts at its base, DAgger's not
    assert 0.0 <= float(by["rippo"]["val_success_untrained"]) <= 1.0
    assert by["dagger"]["val_success_untrained"] == ""
    rows = {r["policy"] for r in csv.DictReader(open(tmp_path / "out" / "results.csv"))}
    assert {"pid (sampled)", "adaptive", "residual PPO (sampled PID base) #0",
            "DAgger (sampled PID teacher) #0"} <= rows
    with pytest.raises(ValueError, match="--learners"):
        quick.main(quick.Args(learners=("nope",)))
