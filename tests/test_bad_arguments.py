"""Bad arguments of the envs' constructors and resets, and of the CLI, found by fuzzing: each is a
``TypeError``/``ValueError`` (or, from the CLI, one line and a nonzero exit) that names the
argument, says what it must be and what was given.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import formation_env
from formation_env.cli import main
from formation_env.envs.batched import MAX_NUM_ENVS
from formation_env.envs.vector import FormationVectorEnv

BAD_NUM_ENVS = [(0, ValueError), (MAX_NUM_ENVS + 1, ValueError), (10**12, ValueError),
                (1e20, TypeError), (float("inf"), TypeError), (float("nan"), TypeError),
                (None, TypeError), ("abc", TypeError), ([2], TypeError),
                (np.array([2]), TypeError), (2.0, TypeError), (True, TypeError)]


@pytest.mark.parametrize(("value", "error"), BAD_NUM_ENVS,
                         ids=[repr(v) for v, _ in BAD_NUM_ENVS])
def test_bad_num_envs_names_it_at_once(value, error):
    """A huge count fails before anything is built (it used to build generators until the
    machine ran out of memory)."""
    with pytest.raises(error, match=r"num_envs must be an integer in \[1, 1048576\], got"):
        FormationVectorEnv(value)


def test_numpy_integer_num_envs_is_accepted():
    assert FormationVectorEnv(np.int64(2)).num_envs == 2


BAD_SEEDS = [(2.5, TypeError), (True, TypeError), (np.float32(1), TypeError),
             (np.array(3), TypeError), ("1", TypeError), (-1, ValueError), (2**64, ValueError)]


@pytest.mark.parametrize(("seed", "error"), BAD_SEEDS, ids=[repr(s) for s, _ in BAD_SEEDS])
def test_bad_seed_names_it_in_every_env(seed, error):
    vec = FormationVectorEnv(2)
    with pytest.raises(error, match=r"seed"):
        vec.reset(seed=seed)
    par = formation_env.parallel_env()
    with pytest.raises(error, match=r"seed must be an integer in \[0, "):
        par.reset(seed=seed)
    env = gym.make("formation_env/Tetrahedron-v2")
    with pytest.raises(error, match=r"seed must be an integer in \[0, "):
        env.reset(seed=seed)


def test_per_env_seeds_are_checked_one_by_one():
    vec = FormationVectorEnv(2)
    with pytest.raises(ValueError, match=r"seed\[1\] must be an integer in \[0, .*got -1"):
        vec.reset(seed=[1, -1])
    with pytest.raises(ValueError, match=r"a list of 2 seeds, got 3"):
        vec.reset(seed=[1, 2, 3])
    vec.reset(seed=[1, None])  # None keeps that env's generator


def test_numpy_integer_seeds_give_the_python_int_episode():
    """Every entry point takes numpy integer seeds, as the same Python int."""
    a = formation_env.parallel_env().reset(seed=3)[0]
    b = formation_env.parallel_env().reset(seed=np.int64(3))[0]
    assert all(np.array_equal(a[k], b[k]) for k in a)
    env = gym.make("formation_env/Tetrahedron-v2")
    np.testing.assert_array_equal(env.reset(seed=np.int64(3))[0], env.reset(seed=3)[0])
    vec = FormationVectorEnv(2)
    np.testing.assert_array_equal(vec.reset(seed=np.int64(3))[0], vec.reset(seed=3)[0])


@pytest.mark.parametrize("options", ["abc", 5, [1]])
def test_reset_options_must_be_a_dict(options):
    with pytest.raises(TypeError, match=r"options must be None or a dict, got"):
        FormationVectorEnv(2).reset(options=options)
    with pytest.raises(TypeError, match=r"options must be None or a dict, got"):
        formation_env.parallel_env().reset(options=options)


def test_unknown_reset_options_are_ignored():
    """PettingZoo's API test passes ``{"options": 1}``: keys the env does not read are ignored,
    the reset is exactly the one without options (observations, infos and state)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ignored silently, not with a warning either
        plain, odd = formation_env.parallel_env(), formation_env.parallel_env()
        (o1, i1), (o2, i2) = plain.reset(seed=0), odd.reset(seed=0, options={"options": 1})
        assert list(o1) == list(o2) and all(np.array_equal(o1[a], o2[a]) for a in o1)
        assert i1.keys() == i2.keys()
        np.testing.assert_array_equal(plain.state(), odd.state())
        plain_vec, odd_vec = FormationVectorEnv(2), FormationVectorEnv(2)
        v1, _ = plain_vec.reset(seed=0)
        v2, _ = odd_vec.reset(seed=0, options={"options": 1})
        np.testing.assert_array_equal(v1, v2)
        a = np.zeros(plain_vec.action_space.shape, dtype=np.float32)  # and so is what follows
        np.testing.assert_array_equal(plain_vec.step(a)[0], odd_vec.step(a)[0])


def _cli(capsys, argv):
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return code, err


@pytest.mark.parametrize(("argv", "message"), [
    (["--seed-start", "9223372036854775807", "--seeds", "2"],
     "argument --seed-start: seeds must be <= 2**63 - 1"),
    (["--seed-start", "9223372036854775808", "--seeds", "1"],
     "argument --seed-start: seeds must be <= 2**63 - 1"),
    (["--seeds", "1000000000000"], "argument --seeds: at most 1048576 seeds"),
])
def test_evaluate_bounds_the_seeds_before_building_them(capsys, tmp_path, argv, message):
    code, err = _cli(capsys, ["evaluate", "--policies", "zero", "--t-final", "0.5",
                              "--no-plots", "--out-dir", str(tmp_path), *argv])
    assert code == 2 and message in err


def test_simulate_record_dt_beyond_t_final_names_it(capsys, tmp_path):
    code, err = _cli(capsys, ["simulate", "--t-final", "0.5", "--record-dt", "0.6", "--out",
                              str(tmp_path / "x.npz")])
    assert code == 2
    assert "argument --record-dt: must be at most --t-final (0.5 s), got 0.6" in err


def test_simulate_api_rejects_record_dt_beyond_t_final():
    from formation_env.core.presets import paper_tetrahedron
    from formation_env.core.simulate import simulate

    with pytest.raises(ValueError, match=r"record_dt must be at most t_final \(0.5 s"):
        simulate(paper_tetrahedron("paper"), "ida-pbc", t_final=0.5, record_dt=0.6)
    assert simulate(paper_tetrahedron("paper"), "ida-pbc", t_final=0.5,
                    record_dt=0.5).t.tolist() == [0.0, 0.5]


def test_reproduce_horizon_shorter_than_its_sampling_names_it(capsys, tmp_path):
    code, err = _cli(capsys, ["reproduce", "--t-final", "0.005", "--out-dir", str(tmp_path)])
    assert code == 2 and "argument --t-final: must be at least 0.01 s" in err


@pytest.mark.parametrize(("axis", "value", "message"), [
    ("u_sat", "0", "argument --values: u_sat = 0: u_sat must be"),
    ("obs_delay", "-1", "argument --values: obs_delay = -1: obs_delay must be"),
])
def test_sweep_value_errors_name_the_values(capsys, tmp_path, axis, value, message):
    code, err = _cli(capsys, ["sweep", "--axis", axis, "--values", value, "--seeds", "1",
                              "--t-final", "0.5", "--no-plots", "--policies", "adaptive",
                              "--out-dir", str(tmp_path)])
    assert code == 2 and message in err


def test_sweep_axis_and_set_of_one_option_clash(capsys, tmp_path):
    code, err = _cli(capsys, ["sweep", "--axis", "obs_noise", "--values", "0.01", "--set",
                              "obs_noise=0.5", "--seeds", "1", "--t-final", "0.5", "--no-plots",
                              "--policies", "adaptive", "--out-dir", str(tmp_path)])
    assert code == 2
    assert "argument --set: the sweep's axis 'obs_noise' sets obs_noise" in err


@pytest.mark.parametrize("command", ["evaluate", "sweep"])
@pytest.mark.parametrize(("factory", "message"), [
    ("nan_later", "agent 'planar_0' got a non-finite action [nan, nan]"),
    ("raise_later", "act raised RuntimeError: boom"),
])
def test_policy_failing_after_its_check_is_one_line(capsys, tmp_path, monkeypatch, command,
                                                    factory, message):
    """A ``module:function`` policy that passes the check step and fails later in the rollout:
    one line on stderr naming the policy, exit status 1, no traceback."""
    (tmp_path / "late_policies.py").write_text(
        "import numpy as np\n"
        "def _later(env, bad):\n"
        "    calls = [0]\n"
        "    def act(obs):\n"
        "        calls[0] += 1\n"
        "        if calls[0] > 3:\n"
        "            return bad(obs)\n"
        "        return {a: np.zeros(env.action_space(a).shape) for a in obs}\n"
        "    return act\n"
        "def nan_later(env):\n"
        "    return _later(env, lambda obs: {a: np.full(env.action_space(a).shape, np.nan)\n"
        "                                    for a in obs})\n"
        "def _boom(obs):\n"
        "    raise RuntimeError('boom')\n"
        "def raise_later(env):\n"
        "    return _later(env, _boom)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    extra = ["--axis", "obs_noise", "--values", "0"] if command == "sweep" else []
    code, err = _cli(capsys, [command, *extra, "--policies", f"late_policies:{factory}",
                              "--seeds", "1", "--t-final", "0.5", "--no-plots", "--out-dir",
                              str(tmp_path / "out")])
    assert code == 1
    assert err.strip() == (f"formation-env {command}: error: policy "
                           f"'late_policies:{factory}': {message}")


def test_sweep_values_are_numbers_given_once():
    from formation_env.sweep import plan_sweep

    with pytest.raises(ValueError, match=r"each value once, got 1 more than once") as info:
        plan_sweep("tetrahedron", "obs_noise", [1, 0.5, 1.0], ["adaptive"], n_seeds=1,
                   t_final=0.5)
    assert info.value.argument == "values"
    with pytest.raises(ValueError, match=r"values must be numbers, got \['a'\]"):
        plan_sweep("tetrahedron", "obs_noise", ["a"], ["adaptive"], n_seeds=1, t_final=0.5)


def test_distributed_policy_spec_with_an_empty_period_is_an_error():
    from formation_env.evaluation import make_runner

    with pytest.raises(ValueError, match=r"'policy:adaptive@': give the control period"):
        make_runner("policy:adaptive@", {})
    assert make_runner("policy:adaptive@0.01", {}).options["dt"] == 0.01


@pytest.mark.parametrize(("kwargs", "max_steps"), [
    ({}, 600), ({"max_episode_steps": 3}, 3), ({"max_steps": 3}, 3),
    ({"max_steps": 5, "max_episode_steps": 3}, 3), ({"max_steps": 3, "max_episode_steps": 5}, 3)])
def test_make_vec_takes_either_episode_length(kwargs, max_steps):
    """gymnasium.make_vec passes the registered max_episode_steps next to the registered
    max_steps; either one alone sets the length, and with both the smaller one ends an
    episode, as gymnasium.make's TimeLimit does over a single env."""
    venv = gym.make_vec("formation_env/Tetrahedron-v2", num_envs=2,
                        vectorization_mode="vector_entry_point", **kwargs)
    assert venv.task.config.max_steps == max_steps
    venv.reset(seed=0)
    zero = np.zeros(venv.action_space.shape, np.float32)
    truncated = [venv.step(zero)[3].all() for _ in range(max_steps)]
    assert truncated == [False] * (max_steps - 1) + [True]


@pytest.mark.parametrize(("value", "error"), [(0, ValueError), (2.5, TypeError)])
def test_make_vec_bad_episode_length_names_it(value, error):
    with pytest.raises(error, match=r"max_episode_steps must be an integer in \[1, "):
        gym.make_vec("formation_env/Tetrahedron-v2", num_envs=2, max_episode_steps=value)


def test_sb3_step_wait_needs_an_accepted_step_async():
    """A rejected step_async leaves nothing behind: step_wait does not step the previous
    action again."""
    pytest.importorskip("stable_baselines3")
    from formation_env.envs.sb3 import FormationVecEnv

    venv = FormationVecEnv(2)
    venv.reset()
    with pytest.raises(RuntimeError, match=r"step_wait\(\) called without an accepted"):
        venv.step_wait()
    a = np.zeros((venv.num_envs, *venv.action_space.shape), np.float32)
    venv.step(a)
    bad = a.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match=r"env 0, agent 'planar_0': action must be finite"):
        venv.step_async(bad)
    with pytest.raises(RuntimeError, match=r"step_wait\(\) called without an accepted"):
        venv.step_wait()


def test_sb3_indices_and_constructor_flags_are_checked():
    pytest.importorskip("stable_baselines3")
    from formation_env.envs.sb3 import FormationVecEnv

    venv = FormationVecEnv(2)
    assert venv.get_attr("render_mode", indices=[0, -1]) == [None, None]
    with pytest.raises(IndexError, match=r"env index 99 out of range for 2 envs"):
        venv.get_attr("render_mode", indices=99)
    with pytest.raises(TypeError, match=r"indices must be ints, got 'a' \(str\)"):
        venv.env_is_wrapped(object, indices=["a"])
    with pytest.raises(ValueError, match=r"set_attr\('foo'\) acts on every env"):
        venv.set_attr("foo", 1, indices=[0])
    venv.set_attr("foo", 1)
    assert venv.foo == 1
    for name in ("view", "num_envs", "task", "_check"):  # the spaces and layout depend on them
        with pytest.raises(ValueError, match=rf"set_attr\({name!r}\): fixed when the env is"):
            venv.set_attr(name, "zzz")
    assert venv.view == "centralized"
    venv.reset()  # still the env it was
    with pytest.raises(TypeError, match=r"agent_id must be True or False, got 'no'"):
        FormationVecEnv(2, view="shared", agent_id="no")
    with pytest.raises(ValueError, match=r"FormationVecEnv does not render"):
        FormationVecEnv(2, render_mode="human")


def test_vec_ppo_hyperparameters_name_their_source(tmp_path):
    """Bad hyperparameters are named by the flag or the yaml entry they came from, before any
    training (a NaN gamma or a zero rollout length used to fail deep inside)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from baselines import vec_ppo

    args = vec_ppo.Args(task="tetrahedron", num_steps=0, runs=str(tmp_path))
    with pytest.raises(ValueError, match=r"--num-steps must be an integer in \[1, "):
        vec_ppo.hyperparameters(args, "formation_env/Tetrahedron-v2", "ippo")
    (tmp_path / "h.yml").write_text("formation_env/Tetrahedron-v2:\n  gamma: .nan\n")
    args = vec_ppo.Args(task="tetrahedron", hyperparams=str(tmp_path / "h.yml"))
    with pytest.raises(ValueError, match=r"h.yml:formation_env/Tetrahedron-v2 gamma must be a "
                                         r"finite number in \(0, 1\], got nan"):
        vec_ppo.hyperparameters(args, "formation_env/Tetrahedron-v2", "ippo")
    (tmp_path / "h.yml").write_text("formation_env/Tetrahedron-v2:\n  n_timesteps: 1e6\n"
                                    "  policy_kwargs: dict(net_arch=[64.0, 64])\n")
    hp = vec_ppo.hyperparameters(args, "formation_env/Tetrahedron-v2", "ippo")[0]
    assert hp["total_timesteps"] == 10**6 and hp["net_arch"] == (64, 64)  # as before the checks
    (tmp_path / "h.yml").write_text("formation_env/Tetrahedron-v2: [1, 2\n")
    with pytest.raises(ValueError, match=r"cannot read it as yaml"):
        vec_ppo.hyperparameters(args, "formation_env/Tetrahedron-v2", "ippo")


def test_benchmark_json_that_cannot_be_written_is_one_line(monkeypatch, tmp_path, capsys):
    """The path check cannot foresee everything (as root, /proc passes it): the write after the
    run is one line naming --json, exit status 2, the tables already printed."""
    from formation_env.lab import benchmark

    monkeypatch.setattr(benchmark, "run_all", lambda **kw: {"rows": []})
    monkeypatch.setattr(benchmark, "format_tables", lambda res: "the tables")
    import formation_env._cli_common as cli_common

    monkeypatch.setattr(cli_common, "unwritable", lambda path: None)  # main imports it from there
    code = benchmark.main(["--no-peers", "--json", str(tmp_path / "missing" / "b.json")])
    out, err = capsys.readouterr()
    assert code == 2 and "the tables" in out and "Traceback" not in err
    assert err.startswith("formation-env benchmark: error: argument --json: cannot write")


def test_benchmark_repeats_are_bounded(capsys):
    from formation_env.lab import benchmark

    with pytest.raises(SystemExit) as info:
        benchmark.main(["--repeats", "1000"])
    assert info.value.code == 2
    assert "argument --repeats: must be an integer in [1, 100], got '1000'" in capsys.readouterr().err


def _mlp_run(path):
    from formation_env.envs.task import EnvConfig, FormationTask
    from formation_env.saved import save_mlp_policy

    task = FormationTask(EnvConfig.make("tetrahedron"))
    rng = np.random.default_rng(0)
    d, k = int(task.obs_total), int(np.sum(task.n_free))
    nets = {"team": [(rng.normal(0, 0.3, (d, 8)).astype(np.float32), np.zeros(8, np.float32)),
                     (rng.normal(0, 0.3, (8, k)).astype(np.float32), np.zeros(k, np.float32))]}
    return save_mlp_policy(nets, path, task="tetrahedron", algo="ppo", view="centralized")


@pytest.mark.parametrize(("text", "message"), [
    ("{not json", r"model.json"),
    ("[1, 2]", r"model.json"),
    ("null", r"model.json"),
])
def test_bad_model_json_is_named_not_a_missing_model(tmp_path, text, message):
    """A run directory whose model.json is broken: the error is about the json (it used to say
    that a model.zip was missing, since the json's backend could not be read)."""
    from formation_env.saved import load_policy

    _mlp_run(tmp_path / "run")
    (tmp_path / "run" / "model.json").write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        load_policy(tmp_path / "run")
    assert "model.zip: no such file" not in str(info.value)


def test_unknown_backend_is_named(tmp_path):
    import json

    from formation_env.saved import load_policy

    _mlp_run(tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "model.json").read_text())
    meta["backend"] = "sb4"
    (tmp_path / "run" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"backend"):
        load_policy(tmp_path / "run")


def test_evaluate_takes_a_policy_npz_path(tmp_path):
    from formation_env.evaluation import make_runner

    path = _mlp_run(tmp_path / "run")
    assert path.suffix == ".npz"
    assert make_runner(str(path), {}).kind == "saved"


def test_shared_policy_vec_env_checks_every_game_before_stepping():
    """A bad action in one game is rejected before any game steps (the games before it used to
    step); wrong shapes, seeds, counts and indices are named."""
    pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
    from formation_env.wrappers import shared_policy_vec_env

    for options in ({}, {"on_invalid_action": "raise"}):
        venv = shared_policy_vec_env(lambda o=options: formation_env.parallel_env("tetrahedron",
                                                                                  **o), 2, seed=0)
        venv.reset()
        a = np.zeros((venv.num_envs, *venv.action_space.shape), np.float32)
        venv.step(a)
        before = [p.unwrapped._batch.q.copy() for p in venv.par_envs]
        bad = a.copy()
        bad[5, 0] = np.nan if not options else 2.0  # game 1, its second agent
        what = "be finite" if not options else r"lie in \[-1, 1\]"
        with pytest.raises(ValueError, match=rf"game 1, agent 'planar_1': action must {what}"):
            venv.step(bad)
        assert all(np.array_equal(b, p.unwrapped._batch.q)
                   for b, p in zip(before, venv.par_envs, strict=True))
    padded = a.copy()
    padded[0, 2] = np.nan  # a planar agent's padding entry: cut off unread
    venv.step(padded)
    with pytest.raises(ValueError, match=r"actions must have shape \(8, 3\) \(one row per agent"):
        venv.step(a[:1])
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, "):
        venv.seed(-1)
    with pytest.raises(TypeError, match=r"seed must be an integer in \[0, .*got 1.5"):
        venv.seed(1.5)
    with pytest.raises(IndexError, match=r"env index 99 out of range for 8 envs"):
        venv.get_attr("render_mode", indices=99)
    venv.close()  # then it no longer steps (it used to, silently)
    with pytest.raises(RuntimeError, match=r"step_async\(\) called after close\(\)"):
        venv.step(a)
    with pytest.raises(RuntimeError, match=r"reset\(\) called after close\(\)"):
        venv.reset()
    venv.close()  # twice is fine
    with pytest.raises(TypeError, match=r"num_vec_envs must be an integer in \[1, 65536\]"):
        shared_policy_vec_env(lambda: formation_env.parallel_env("tetrahedron"), 2.0)


def test_mlp_weights_must_be_finite_numbers(tmp_path):
    """A NaN weight makes every action NaN: rejected when saved and when loaded, naming the
    layer; so are an empty algo and a negative step count."""
    from formation_env.saved import load_policy, save_mlp_policy

    path = _mlp_run(tmp_path / "ok")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    nets = {"team": [(arrays["team/0/W"], arrays["team/0/b"]),
                     (arrays["team/1/W"], arrays["team/1/b"])]}
    bad = {"team": [(arrays["team/0/W"].copy(), arrays["team/0/b"]), nets["team"][1]]}
    bad["team"][0][0][0, 0] = np.nan
    with pytest.raises(ValueError, match=r"network 'team' layer 0: team/0/W has non-finite "):
        save_mlp_policy(bad, tmp_path / "bad", task="tetrahedron", algo="ppo",
                        view="centralized")
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match=r"algo must be a non-empty string"):
        save_mlp_policy(nets, tmp_path / "bad", task="tetrahedron", algo="", view="centralized")
    with pytest.raises(ValueError, match=r"total_timesteps must be an integer in \[0, "):
        save_mlp_policy(nets, tmp_path / "bad", task="tetrahedron", algo="ppo",
                        view="centralized", total_timesteps=-5)
    arrays["team/1/b"] = np.full_like(arrays["team/1/b"], np.inf)
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=r"layer 1: team/1/b has non-finite entries"):
        load_policy(tmp_path / "ok").load()
    arrays["team/1/b"] = np.array(["a"] * arrays["team/1/b"].size)
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=r"policy.npz: network 'team' layer 1: team/1/b must be "
                                         r"real"):
        load_policy(tmp_path / "ok").load()


# --- issue 34: saved MLP weights, the CLI's last tracebacks, labels, --markdown ------------------


def _mlp_arrays(tmp_path):
    path = _mlp_run(tmp_path / "ok")
    with np.load(path) as z:
        return path, {k: z[k] for k in z.files}


def test_float32_overflowing_weights_are_refused_at_save_and_at_load(tmp_path, capsys):
    """Weights finite as float64 but beyond float32 (1e300) used to load (checked before the
    cast), act NaN and evaluate as every episode a collision, exit 0; save_mlp_policy wrote
    them as inf. Now: one line naming the file and the array, at save and at load."""
    from formation_env.saved import load_policy, save_mlp_policy

    path, arrays = _mlp_arrays(tmp_path)
    big = {k: v.astype(np.float64) for k, v in arrays.items()}
    big["team/0/W"][1, 2] = 1e300
    nets = {"team": [(big["team/0/W"], big["team/0/b"]), (big["team/1/W"], big["team/1/b"])]}
    with pytest.raises(ValueError, match=r"network 'team' layer 0: team/0/W has entries beyond "
                                         r"the float32 range \(largest \|entry\| 1e\+300"):
        save_mlp_policy(nets, tmp_path / "bad", task="tetrahedron", algo="ppo",
                        view="centralized")
    assert not (tmp_path / "bad").exists()
    np.savez(path, **big)  # written by hand, as float64
    with pytest.raises(ValueError, match=r"policy.npz: network 'team' layer 0: team/0/W has "
                                         r"entries beyond the float32 range"):
        load_policy(tmp_path / "ok").load()
    code, err = _cli(capsys, ["evaluate", "--scenario", "tetrahedron", "--policies",
                              str(tmp_path / "ok"), "--seeds", "1", "--t-final", "0.1",
                              "--no-plots", "--out-dir", str(tmp_path / "out")])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "argument --policies" in err and "team/0/W" in err and "policy.npz" in err


def test_saved_policy_acting_non_finite_is_refused_before_the_rollout(tmp_path, capsys):
    """Finite float32 weights whose products overflow (3e38 on both layers) act NaN: evaluate
    checks a saved policy's actions as it checks module:function ones, naming the agent."""
    path, arrays = _mlp_arrays(tmp_path)
    arrays["team/0/W"][:] = 3e38
    arrays["team/1/W"][:] = 3e38
    arrays["team/1/W"][:, ::2] = -3e38  # inf - inf in the output layer: NaN
    np.savez(path, **arrays)
    code, err = _cli(capsys, ["evaluate", "--scenario", "tetrahedron", "--policies",
                              str(tmp_path / "ok"), "--seeds", "1", "--t-final", "0.1",
                              "--no-plots", "--out-dir", str(tmp_path / "out")])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "argument --policies" in err and "got a non-finite action" in err
    assert not (tmp_path / "out" / "episodes.csv").exists()


def test_npz_member_that_is_not_an_array_is_one_line(tmp_path, capsys):
    """An npz member that is not a .npy file (np.load gives its bytes) used to be an
    AttributeError traceback in _load_mlp."""
    import zipfile

    from formation_env.saved import load_policy

    path, arrays = _mlp_arrays(tmp_path)
    del arrays["team/1/b"]
    np.savez(path, **arrays)
    with zipfile.ZipFile(path, "a") as z:
        z.writestr("team/1/b", b"not an array")
    with pytest.raises(ValueError, match=r"policy.npz: network 'team' layer 1: team/1/b must be "
                                         r"an array, got bytes"):
        load_policy(tmp_path / "ok").load()
    code, err = _cli(capsys, ["evaluate", "--scenario", "tetrahedron", "--policies",
                              str(tmp_path / "ok"), "--seeds", "1", "--t-final", "0.1",
                              "--no-plots", "--out-dir", str(tmp_path / "out")])
    assert code == 2 and "argument --policies" in err and "team/1/b" in err


@pytest.mark.parametrize("where", ["option", "value", "env_options"])
def test_deeply_nested_json_is_one_line(tmp_path, capsys, where):
    """JSON nested 100,000 deep (in --set, or in model.json) used to be a RecursionError; so
    was JSON that loads but nests deeper than any option (it recursed in the checks)."""
    deep, loadable = "[" * 100_000 + "]" * 100_000, "[" * 500 + "1" + "]" * 500
    argv = ["evaluate", "--scenario", "tetrahedron", "--seeds", "1", "--t-final", "0.1",
            "--no-plots", "--out-dir", str(tmp_path / "out")]
    if where == "env_options":
        import json

        _mlp_run(tmp_path / "run")
        meta = json.loads((tmp_path / "run" / "model.json").read_text())
        meta["env_options"]["mass_range"] = "@"
        text = json.dumps(meta).replace('"@"', loadable)
        (tmp_path / "run" / "model.json").write_text(text)
        code, err = _cli(capsys, [*argv, "--policies", str(tmp_path / "run")])
        assert code == 2 and "model.json" in err and "env_options.mass_range" in err
        (tmp_path / "run" / "model.json").write_text(text.replace(loadable, deep))
        code, err = _cli(capsys, [*argv, "--policies", str(tmp_path / "run")])
        assert code == 2 and "model.json" in err and "nested too deeply" in err
        return
    value = deep if where == "option" else loadable
    code, err = _cli(capsys, [*argv, "--policies", "zero", "--set", f"mass_range={value}"])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "argument --set" in err and "mass_range" in err and "nested" in err


@pytest.mark.parametrize(("argv", "message"), [
    (["--t-final", "1e308"], "argument --t-final: t_final = 1e+308 s at dt = 0.05 s"),
    (["--scenario", "hard_tetrahedron", "--set", "collision_dist=100"],
     "argument --set: env options {'collision_dist': 100} on 'hard_tetrahedron': could not "
     "sample an initial condition"),
    (["--set", "dt=" + "1" * 5000], "argument --set: dt: Exceeds the limit (4300 digits)"),
    (["--set", "scenario=tetrahedron"], "argument --set: scenario is not an env option"),
    (["--seeds", str(10**23)], "argument --seeds: at most 1048576 seeds"),
])
def test_cli_refuses_before_any_work_in_one_line(capsys, tmp_path, argv, message):
    """Each used to be a traceback (OverflowError, RuntimeError during the rollout), a message
    without the option (or naming another one: --seed-start for --seeds)."""
    code, err = _cli(capsys, ["evaluate", "--policies", "zero", "--seeds", "1", "--t-final",
                              "0.1", "--no-plots", "--out-dir", str(tmp_path), *argv])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert message in err
    assert not (tmp_path / "episodes.csv").exists()


def test_sweep_refuses_a_scenario_option_too(capsys, tmp_path):
    code, err = _cli(capsys, ["sweep", "--axis", "obs_noise", "--values", "0", "--policies",
                              "zero", "--seeds", "1", "--t-final", "0.1", "--no-plots",
                              "--out-dir", str(tmp_path), "--set", "scenario=tetrahedron"])
    assert code == 2 and "argument --set: scenario is not an env option" in err


@pytest.mark.parametrize("seed", [str(2**64), str(2**70), "1" * 5000])
def test_simulate_seed_is_within_the_documented_range(capsys, tmp_path, seed):
    """Seeds are documented in [0, 2**64 - 1]; simulate --seed 2**70 used to run."""
    code, err = _cli(capsys, ["simulate", "--scenario", "random_4", "--seed", seed, "--t-final",
                              "0.1", "--out", str(tmp_path / "r.npz")])
    assert code == 2 and "argument --seed: must be an integer in [0, 2**64 - 1]" in err
    assert len(err) < 300 and not (tmp_path / "r.npz").exists()


def test_labels_with_a_suffix_of_their_own_stay_unique(capsys, tmp_path):
    """--labels 'a#2' a a gave two rows labelled a#2."""
    import csv

    code, _ = _cli(capsys, ["evaluate", "--policies", "zero", "zero", "zero", "--labels", "a#2",
                            "a", "a", "--seeds", "1", "--t-final", "0.1", "--no-plots",
                            "--out-dir", str(tmp_path)])
    assert code == 0
    with open(tmp_path / "episodes.csv") as fh:
        labels = [row["policy"] for row in csv.DictReader(fh)]
    assert labels == ["a#2", "a", "a#3"]


@pytest.mark.parametrize("name", ["episodes.csv", "results.md", "results.csv",
                                  "error_vs_time.png"])
def test_markdown_path_written_by_another_output_is_refused(capsys, tmp_path, name):
    """--markdown <out-dir>/episodes.csv overwrote the per-episode CSV with the table."""
    code, err = _cli(capsys, ["evaluate", "--policies", "zero", "--seeds", "1", "--t-final",
                              "0.1", "--out-dir", str(tmp_path / "out"), "--markdown",
                              str(tmp_path / "out" / ".." / "out" / name)])
    assert code == 2 and "argument --markdown" in err and f"written as {name}" in err
    assert not (tmp_path / "out").exists()
