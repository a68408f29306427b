"""Saved policies (formation_env.saved) and ``module:function`` policies of the evaluation.

One format: :func:`save_policy` writes ``model.zip`` + ``model.json`` (+ ``vecnormalize.npz``),
:func:`load_policy` checks it (errors name the file and the key, one line from the CLI) and acts
deterministically; ``formation-env evaluate`` reads it, and drives any importable policy factory.
An SB3 ``model.zip`` (and an older run's ``vecnormalize.pkl``) unpickles: it loads only with
``trust=True`` / ``--trust-pickle``.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli as run

from formation_env import EnvConfig, FormationGymEnv, __version__, parallel_env
from formation_env.cli import build_parser
from formation_env.evaluation import EVAL_SEED_START, METRICS, make_runner, rollout
from formation_env.saved import (
    FORMAT,
    FORMAT_VERSION,
    INTERFACE_OPTIONS,
    SavedPolicy,
    load_policy,
    save_policy,
)

sb3 = pytest.importorskip("stable_baselines3")

OPTIONS = {"action_mode": "residual", "obs_u_ref": True, "max_steps": 40}


def one_line_error(code, err, *names) -> str:
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


EVAL = ["evaluate", "--seeds", "2", "--t-final", "1", "--no-plots", "--no-progress",
        "--trust-pickle"]


def _ppo(env):
    return sb3.PPO("MlpPolicy", env, n_steps=16, batch_size=16, seed=0, device="cpu",
                   policy_kwargs={"net_arch": [8]})


@pytest.fixture(scope="module")
def centralized(tmp_path_factory):
    """An untrained PPO on tetrahedron (residual, u_ref observed), saved with VecNormalize."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: FormationGymEnv("tetrahedron", **OPTIONS)]))
    venv.reset()
    for _ in range(5):  # statistics that are not the identity
        venv.step(np.zeros((1, *venv.action_space.shape), np.float32))
    model = _ppo(venv)
    run_dir = tmp_path_factory.mktemp("central")
    save_policy(model, run_dir, task="tetrahedron", options=OPTIONS, algo="rppo",
                view="centralized", vecnormalize=venv, extra={"note": "test"})
    return run_dir


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """An untrained parameter-sharing PPO on tetrahedron (padded per-agent spaces)."""
    from formation_env.wrappers import shared_policy_vec_env

    venv = shared_policy_vec_env(lambda: parallel_env("tetrahedron", action_mode="residual"), 1,
                                 seed=0)
    model = _ppo(venv)
    run_dir = tmp_path_factory.mktemp("shared")
    save_policy(model, run_dir, task="tetrahedron", options={"action_mode": "residual"},
                algo="ppo_shared", view="shared")
    return run_dir


def test_model_json_records_the_format(centralized):
    meta = json.loads((centralized / "model.json").read_text())
    cfg = EnvConfig.make("tetrahedron", **OPTIONS)
    full = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()
            if k not in ("scenario", "render_mode")}
    assert meta["format"] == FORMAT and meta["format_version"] == 1 and FORMAT_VERSION == 2
    assert meta["package_version"] == __version__ and meta["sb3_version"] == sb3.__version__
    assert meta["sb3_class"] == "PPO" and meta["algo"] == "rppo"
    assert meta["task"] == "tetrahedron" and meta["view"] == "centralized"
    assert meta["env_options"] == full  # every option, the task's own included
    assert meta["env_options"]["init"] == "random" and meta["env_options"]["max_steps"] == 40
    assert meta["interface"] == {k: full[k] for k in INTERFACE_OPTIONS}
    assert meta["interface"]["action_mode"] == "residual" and meta["interface"]["obs_u_ref"]
    env = FormationGymEnv("tetrahedron", **OPTIONS)
    assert meta["observation_shape"] == list(env.observation_space.shape)
    assert meta["action_shape"] == list(env.action_space.shape)
    assert meta["normalize"] is True and (centralized / "vecnormalize.npz").is_file()
    assert not (centralized / "vecnormalize.pkl").exists()  # nothing pickled
    assert meta["extra"] == {"note": "test"} and meta["total_timesteps"] == 0


@pytest.mark.parametrize("where", ["", "model.zip", "model.json"])
def test_load_policy_is_lazy_and_acts_deterministically(centralized, where):
    policy = load_policy(centralized / where if where else centralized, trust=True)
    assert isinstance(policy, SavedPolicy) and policy._model is None  # json only, so far
    assert policy.task == "tetrahedron" and policy.view == "centralized"
    assert policy.env_options["mass_range"] == (0.9, 1.1)  # tuples again
    env = policy.make_env()
    obs, _ = env.reset(seed=EVAL_SEED_START)
    a = policy.act(obs)
    assert policy._model is not None and a.shape == env.action_space.shape
    want, _ = policy.model.predict(policy.vecnormalize.normalize_obs(obs), deterministic=True)
    np.testing.assert_array_equal(a, np.clip(want, -1, 1))
    np.testing.assert_array_equal(policy.act(obs[None])[0], a)  # batches too
    env.step(a.astype(np.float32))


def test_act_takes_per_agent_dicts(centralized, shared):
    central = load_policy(centralized, trust=True)
    penv = parallel_env("tetrahedron", **central.env_options)
    obs, _ = penv.reset(seed=EVAL_SEED_START)
    with pytest.raises(ValueError, match=r"observations must have shape \(66,\)"):
        central.act(np.zeros(57))
    flat = central.act(np.concatenate([obs[a] for a in penv.possible_agents]))
    acts = central.act(obs)
    assert {a: v.shape for a, v in acts.items()} == {a: penv.action_space(a).shape
                                                      for a in penv.possible_agents}
    np.testing.assert_allclose(np.concatenate([acts[a] for a in penv.possible_agents]), flat,
                               rtol=1e-6)

    policy = load_policy(shared, trust=True)
    env = policy.make_env()  # a ParallelEnv: act pads each agent's observation itself
    obs, _ = env.reset(seed=EVAL_SEED_START)
    acts = policy.act(obs)
    assert {a: v.shape for a, v in acts.items()} == {a: env.action_space(a).shape
                                                      for a in env.possible_agents}
    env.step(acts)
    width = policy.observation_shape[0]
    for a in env.possible_agents:
        padded = np.zeros(width, np.float32)
        padded[:obs[a].size] = obs[a]
        # one observation vs a batch of four: float32 matmuls may differ in the last bits
        np.testing.assert_allclose(policy.act(padded)[: acts[a].size], acts[a], rtol=1e-5,
                                   atol=1e-8, err_msg=a)
    with pytest.raises(ValueError, match="one entry per agent"):
        policy.act({"planar_0": obs["planar_0"]})


def test_saved_policy_evaluates_like_its_runner(centralized, shared, tmp_path, capsys):
    for run_dir in (centralized, shared):
        code, out, err = run([*EVAL, "--scenario", "hard_tetrahedron", "--out-dir",
                              str(tmp_path / run_dir.name), "--policies", str(run_dir)], capsys)
        assert code == 0, err
        # trained on tetrahedron: the table says what differs in the evaluated physics
        assert "trained with different mass_range, obs_noise, u_sat" in out


@pytest.mark.parametrize("version", [None, 0])
def test_format_0_model_json_is_one_clear_error(centralized, tmp_path, version, capsys):
    """A model.json of format 0 (the training scripts' before format 1: no format keys, the
    view under "interface") is no longer read: one error naming the file, what it holds and
    how to save the model again, from load_policy and from the command line."""
    run_dir = tmp_path / "legacy"
    run_dir.mkdir()
    for name in ("model.zip", "vecnormalize.npz"):
        (run_dir / name).write_bytes((centralized / name).read_bytes())
    meta = {"algo": "rppo", "sb3_class": "PPO", "interface": "centralized",
            "scenario": "tetrahedron", "env_scenario": "tetrahedron", "env_options": OPTIONS,
            "normalize": True, "total_timesteps": 0}
    if version is not None:
        meta.update(format="formation_env.saved_policy", format_version=version)
    (run_dir / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError) as info:
        load_policy(run_dir, trust=True)
    message = str(info.value)
    assert message.startswith(f"{run_dir / 'model.json'}: a format-0 model.json")
    assert "'env_scenario'" in message and "save_policy" in message
    code, _, err = run([*EVAL, "--scenario", "tetrahedron", "--out-dir", str(tmp_path / "ev"),
                        "--policies", str(run_dir)], capsys)
    assert code == 2 and "a format-0 model.json" in err and "Traceback" not in err


def test_save_policy_rejects_bad_input_and_writes_nothing(tmp_path):
    model = _ppo(FormationGymEnv("triangle"))
    good = dict(task="triangle", options={}, algo="ppo", view="centralized")
    for change, match in [({"task": "pentagram"}, "unknown task"),
                          ({"view": "decentralized"}, "view must be"),
                          ({"task": "square"}, "do not fit"),
                          ({"view": "shared"}, "do not fit"),
                          ({"options": {"dt": -1.0}}, "dt"),
                          ({"options": {"scenario": "square"}}, "scenario"),
                          ({"interface": ["dt", "u_sat"]}, "not interface options")]:
        with pytest.raises(ValueError, match=match):
            save_policy(model, tmp_path / "run", **{**good, **change})
        assert not (tmp_path / "run").exists()
    out = save_policy(model, tmp_path / "run", **good, interface=["dt", "action_mode"])
    assert json.loads(out.with_suffix(".json").read_text())["interface"] == {
        "dt": 0.05, "action_mode": "force"}


def _copy(src: Path, dest: Path, meta) -> Path:
    dest.mkdir()
    for name in ("model.zip", "vecnormalize.npz", "vecnormalize.pkl"):
        if (src / name).exists():
            (dest / name).write_bytes((src / name).read_bytes())
    (dest / "model.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
    return dest


def _changed(src: Path, **changes) -> dict:
    meta = json.loads((src / "model.json").read_text())
    for key, value in changes.items():
        if value is KeyError:
            del meta[key]
        else:
            meta[key] = value
    return meta


@pytest.mark.parametrize("changes, names", [
    ({"task": KeyError}, ["missing key 'task'"]),
    ({"task": "pentagram"}, ["'task'", "pentagram"]),
    ({"view": "decentralized"}, ["'view'", "'decentralized'"]),
    ({"format": "other"}, ["'format'", "'other'"]),
    ({"format_version": 7}, ["'format_version'", "7", "newer"]),
    ({"format_version": "1"}, ["'format_version'", "'1'"]),
    ({"observation_shape": [3, 0]}, ["'observation_shape'"]),
    ({"observation_shape": [99]}, ["observation_shape", "[99]", "(66,)"]),
    ({"interface": {"u_sat": 1.0}}, ["'interface'", "u_sat"]),
    ({"interface": {"dt": "fast"}}, ["interface.dt", "'fast'"]),
    ({"interface": {"dt": 0.1}}, ["interface.dt", "env_options.dt"]),
    ({"env_options": {"no_such_option": 1}}, ["env_options", "no_such_option"]),
    ({"env_options": {"u_max": float("inf")}}, ["env_options.u_max"]),
    ({"sb3_class": KeyError}, ["missing key 'sb3_class'"]),
    ({"sb3_class": "NoSuchAlgo"}, ["'sb3_class'", "'NoSuchAlgo'"]),
    ({"normalize": "yes"}, ["'normalize'", "'yes'"]),
    ({"extra": []}, ["'extra'"]),
])
def test_bad_model_json_is_one_line_naming_file_and_key(changes, names, centralized, tmp_path,
                                                       capsys):
    run_dir = _copy(centralized, tmp_path / "run", _changed(centralized, **changes))
    code, _, err = run([*EVAL, "--scenario", "tetrahedron", "--out-dir", str(tmp_path / "ev"),
                        "--policies", str(run_dir)], capsys)
    line = one_line_error(code, err, "--policies", *names)
    assert "model.json" in line or "model.zip" in line
    assert not (tmp_path / "ev").exists()


def test_missing_vecnormalize(centralized, tmp_path, capsys):
    run_dir = _copy(centralized, tmp_path / "run", _changed(centralized))
    (run_dir / "vecnormalize.npz").unlink()
    code, _, err = run([*EVAL, "--out-dir", str(tmp_path / "ev"), "--policies",
                        str(run_dir / "model.zip")], capsys)
    one_line_error(code, err, "--policies", "vecnormalize.npz", "vecnormalize.pkl")


# --- module:function policies -------------------------------------------------------------------


def test_callable_policies_match_the_builtin_ones(tmp_path, capsys):
    code, out, err = run([*EVAL, "--scenario", "tetrahedron", "--out-dir", str(tmp_path / "ev"),
                          "--policies", "adaptive", "callable_policy_fixture:zero_residual",
                          "zero", "callable_policy_fixture:zero_function",
                          "callable_policy_fixture:saturating",
                          "formation_env.policies:IdaPbcPolicy"], capsys)
    assert code == 0, err
    rows = {line.split("|")[1].strip(): line.split("|")[2:] for line in out.splitlines()
            if line.startswith("| ") and "---" not in line}
    assert rows["zero_residual"] == rows["adaptive"]
    assert rows["zero_function"] == rows["zero"]
    assert {"saturating", "IdaPbcPolicy"} <= set(rows)


def test_callable_runner_is_driven_like_the_distributed_policies():
    base = {}
    seeds = [EVAL_SEED_START, EVAL_SEED_START + 1]
    r = make_runner("callable_policy_fixture:zero_residual", base, scenario="tetrahedron")
    assert r.kind == "callable" and r.options["action_mode"] == "residual"
    learned = rollout(r, "tetrahedron", seeds, t_final=1.0)
    adaptive = rollout(make_runner("adaptive", base), "tetrahedron", seeds, t_final=1.0)
    np.testing.assert_array_equal(learned.max_err, adaptive.max_err)
    for m in METRICS:
        np.testing.assert_array_equal(learned.metrics[m], adaptive.metrics[m])


def test_a_saved_policy_is_a_callable_policy_too(centralized):
    """load_policy(path).act takes and gives per-agent dicts: the callable runner drives it."""
    from formation_env.evaluation import CallableRunner

    policy = load_policy(centralized, trust=True)
    seeds = [EVAL_SEED_START, EVAL_SEED_START + 1]
    as_model = make_runner(str(centralized), {}, trust=True)
    as_callable = CallableRunner("c", "x:y", as_model.options, lambda env: policy)
    a = rollout(as_model, "tetrahedron", seeds, t_final=1.0)
    b = rollout(as_callable, "tetrahedron", seeds, t_final=1.0)
    np.testing.assert_allclose(a.max_err, b.max_err, rtol=1e-7)  # batch of 2 vs 2 batches of 1


@pytest.mark.parametrize("spec, names", [
    ("no_such_module_xyz:make", ["cannot import module 'no_such_module_xyz'"]),
    ("callable_policy_fixture:nope", ["no attribute 'nope'"]),
    ("callable_policy_fixture:NOT_CALLABLE", ["not callable"]),
    ("callable_policy_fixture:wrong_shape", ["callable_policy_fixture:wrong_shape", "shape"]),
    ("callable_policy_fixture:missing_agent", ["missing action", "planar_0"]),
    ("callable_policy_fixture:non_finite", ["non-finite"]),
    ("callable_policy_fixture:not_a_policy", ["act(observations)", "int"]),
    ("callable_policy_fixture:factory_raises", ["factory raised RuntimeError",
                                                "no checkpoint here"]),
    ("callable_policy_fixture:act_raises", ["act raised KeyError", "agent_7"]),
    ("callable_policy_fixture:bad_interface", ["u_sat", "interface"]),
])
def test_bad_callable_policy_is_one_line(spec, names, tmp_path, capsys):
    code, _, err = run([*EVAL, "--out-dir", str(tmp_path / "ev"), "--policies", spec], capsys)
    one_line_error(code, err, "--policies", *names)
    assert not (tmp_path / "ev").exists()


def test_evaluate_help_documents_callable_policies(capsys):
    code, out, _ = run(["evaluate", "--help"], capsys)
    text = " ".join(out.split())
    assert code == 0 and "module:function" in text and "act(observations) -> actions" in text


# --- trust: files that unpickle load only when asked to -----------------------------------------


class _Touch:
    """Unpickles into ``Path(path).touch()``: a harmless stand-in for a command a crafted pickle
    would run."""

    def __init__(self, path):
        self.path = Path(path)

    def __reduce__(self):
        return (Path.touch, (self.path,))


def _crafted_zip(path: Path, marker: Path) -> None:
    """A model.zip whose ``data`` holds a serialized (cloudpickled) object, as SB3 writes them."""
    import base64
    import pickle
    import zipfile

    blob = base64.b64encode(pickle.dumps(_Touch(marker))).decode()
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps({"policy_class": {":type:": "<class 'type'>",
                                                        ":serialized:": blob}}))


@pytest.mark.parametrize("crafted", ["vecnormalize.pkl", "model.zip"])
def test_a_crafted_pickle_is_refused_without_trust(centralized, tmp_path, capsys, crafted):
    """`evaluate --policies <run>` used to unpickle vecnormalize.pkl (and SB3 model.zip): a
    crafted file ran a command. Without trust nothing is unpickled: one line saying how to opt
    in; with trust the same file does run (it is the opt-in that protects)."""
    import pickle

    from formation_env.saved import UntrustedPickleError

    marker = tmp_path / "ran"
    run_dir = _copy(centralized, tmp_path / "run", _changed(centralized))
    if crafted == "vecnormalize.pkl":  # an older run's statistics, pickled
        (run_dir / "vecnormalize.npz").unlink()
        (run_dir / "vecnormalize.pkl").write_bytes(pickle.dumps(_Touch(marker)))
    else:
        _crafted_zip(run_dir / "model.zip", marker)
    with pytest.raises(UntrustedPickleError, match=r"trust=True.*--trust-pickle"):
        load_policy(run_dir).load()
    ev = [a for a in EVAL if a != "--trust-pickle"]
    code, _, err = run([*ev, "--scenario", "tetrahedron", "--out-dir", str(tmp_path / "ev"),
                        "--policies", str(run_dir)], capsys)
    one_line_error(code, err, "--policies", "unpickling", "--trust-pickle")
    assert not marker.exists() and not (tmp_path / "ev").exists()
    with pytest.raises(ValueError):  # trusted: unpickled (it runs), then it is no model
        load_policy(run_dir, trust=True).load()
    assert marker.exists()


def test_pickled_statistics_of_an_older_run_load_with_trust_and_act_the_same(centralized,
                                                                              tmp_path):
    """A run saved before vecnormalize.npz holds vecnormalize.pkl: read with trust, converted to
    the same arrays, the same actions."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    new = load_policy(centralized, trust=True)
    venv = VecNormalize(DummyVecEnv([lambda: FormationGymEnv("tetrahedron", **OPTIONS)]))
    venv.obs_rms.mean, venv.obs_rms.var = new.vecnormalize.mean, new.vecnormalize.var
    venv.obs_rms.count = new.vecnormalize.count
    run_dir = _copy(centralized, tmp_path / "old", _changed(centralized))
    (run_dir / "vecnormalize.npz").unlink()
    venv.save(str(run_dir / "vecnormalize.pkl"))
    old = load_policy(run_dir, trust=True)
    obs = np.random.default_rng(1).normal(size=(5, *new.observation_shape)).astype(np.float32)
    np.testing.assert_array_equal(old.act(obs), new.act(obs))
    np.testing.assert_array_equal(venv.normalize_obs(obs), new.vecnormalize.normalize_obs(obs)
                                  .astype(np.float32))


@pytest.mark.parametrize(("change", "message"), [
    ({"var": -np.ones(66)}, "var must be >= 0"),
    ({"mean": np.full(66, np.nan)}, "mean has non-finite entries"),
    ({"mean": np.zeros(5), "var": np.ones(5)}, "statistics of shape (5,)"),
    ({"clip_obs": np.array(0.0)}, "clip_obs must be a finite number > 0"),
    ({"count": None}, "missing arrays ['count']"),
])
def test_bad_statistics_npz_is_named(centralized, tmp_path, change, message):
    run_dir = _copy(centralized, tmp_path / "run", _changed(centralized))
    with np.load(centralized / "vecnormalize.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(change)
    np.savez(run_dir / "vecnormalize.npz", **{k: v for k, v in arrays.items() if v is not None})
    with pytest.raises(ValueError, match="vecnormalize.npz") as info:
        load_policy(run_dir, trust=True).load()
    assert message in str(info.value)


def test_replay_loads_an_sb3_model_with_trust_pickle_only(centralized, tmp_path, capsys):
    """``replay`` had no --trust-pickle: an SB3 run could not be replayed at all."""
    argv = ["replay", "--policy", str(centralized), "--t-final", "0.5",
            "--out", str(tmp_path / "ep.html")]
    code, _, err = run(argv, capsys)
    one_line_error(code, err, "--policy", "unpickling", "--trust-pickle")
    assert not (tmp_path / "ep.html").exists()
    code, out, err = run([*argv, "--trust-pickle"], capsys)
    assert code == 0, err
    assert out.startswith("tetrahedron / rppo / seed") and (tmp_path / "ep.html").is_file()
    assert "--trust-pickle" in " ".join(
        build_parser()._subparsers._group_actions[0].choices["replay"].format_help().split())


def test_a_residual_sb3_model_on_the_true_state_is_privileged(centralized):
    """The fixture's interface is residual with the default reference_input="true": the
    reference it adds to reads the true state."""
    from formation_env.evaluation import PRIVILEGED

    r = make_runner(str(centralized), {}, trust=True)
    assert r.information == "privileged" and r.note == PRIVILEGED
    assert load_policy(centralized).privileged == "privileged base"
