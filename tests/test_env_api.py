"""API conformance of the envs: PettingZoo and Gymnasium checkers, registry, seeding, copies,
bad input, SuperSuit/SB3 parameter sharing, and the examples.

Physics and behaviour are in ``test_env_behaviour.py``; the reference policies in
``test_policies.py``.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from helpers import canon
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

import formation_env
from formation_env.registration import ENV_IDS, MAX_EPISODE_STEPS

ROOT = Path(__file__).resolve().parents[1]
AGENTS = ["planar_0", "planar_1", "planar_2", "free_0"]
OBS_BLOCKS = dict(obs_theta=True, obs_u_ref=True, obs_time=True)

# The checkers warn about unbounded Box observation spaces and about agents with different
# observation sizes; both are by design here (planar agents observe 2 velocities, the free one 3).
checker_warnings = pytest.mark.filterwarnings(
    "ignore:.*observation space.*:UserWarning",
    "ignore:.*Observations are different shapes.*:UserWarning",
    "ignore:.*different observation space sizes.*:UserWarning",
    "ignore:.*infinity.*:UserWarning",
    "ignore:.*Box .*bound.*:UserWarning",
)


# -------------------------------------------------------------------------------------------------
# helpers
def zero_actions(env):
    return {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.possible_agents}


def random_actions(env, rng, scale=1.0):
    return {a: (scale * rng.uniform(-1, 1, env.action_space(a).shape)).astype(np.float32)
            for a in env.possible_agents}


def record(env, n_steps, action_seed, first_seed, reset_every=None, options=None):
    """Seeded random rollout of ``n_steps`` steps; unseeded resets whenever an episode ends and
    every ``reset_every`` steps. Returns a list of canonical per-step records."""
    rng = np.random.default_rng(action_seed)
    out = [canon(env.reset(seed=first_seed, options=options)) + (canon(env.state()),)]
    for k in range(1, n_steps + 1):
        obs, rew, term, trunc, infos = env.step(random_actions(env, rng))
        out.append(canon((obs, rew, term, trunc, infos, env.state())))
        if not env.agents or (reset_every and k % reset_every == 0):
            out.append(canon(env.reset()) + (canon(env.state()),))
    return out


def load_example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


CONFIGS = [
    pytest.param(dict(scenario=s, action_mode=m, frame=f, **OBS_BLOCKS), id=f"{s}-{m}-{f}")
    for s in ("paper_tetrahedron", "tetrahedron")
    for m in ("force", "residual")
    for f in ("world", "local")
]


# -------------------------------------------------------------------------------------------------
# PettingZoo checkers
@checker_warnings
@pytest.mark.parametrize("cfg", CONFIGS)
def test_pettingzoo_checkers(cfg):
    parallel_api_test(formation_env.parallel_env(**cfg), num_cycles=200)
    parallel_seed_test(lambda: formation_env.parallel_env(**cfg), num_cycles=200)
    api_test(formation_env.env(**cfg), num_cycles=100)


@checker_warnings
def test_pettingzoo_checkers_plain_options():
    parallel_api_test(formation_env.parallel_env("tetrahedron", obs_noise=0.1), num_cycles=200)
    api_test(formation_env.env("paper_tetrahedron"), num_cycles=100)


@pytest.mark.parametrize(
    "cfg",
    [dict(scenario="tetrahedron", frame="local", obs_noise=0.05, max_steps=120, **OBS_BLOCKS),
     dict(scenario="tetrahedron", action_mode="residual", max_steps=150, u_sat=50.0),
     dict(scenario="paper_tetrahedron", action_mode="residual", reference="ida-pbc",
          max_steps=200, backend="numpy", substeps=2)],
    ids=["force-local-noise", "residual-usat", "numpy-backend"],
)
def test_determinism_over_many_steps_with_resets(cfg):
    """Same seed -> the same observations, rewards, flags, infos and state, bit for bit, over
    >= 500 steps with resets in between (pettingzoo's parallel_seed_test stops after one step:
    it breaks on ``any(terminations)``, which is true for any non-empty dict)."""
    n = 160 if cfg.get("backend") == "numpy" else 520
    a = record(formation_env.parallel_env(**cfg), n, action_seed=7, first_seed=123, reset_every=97)
    b = record(formation_env.parallel_env(**cfg), n, action_seed=7, first_seed=123, reset_every=97)
    assert len(a) == len(b) > n
    for k, (ra, rb) in enumerate(zip(a, b, strict=True)):
        assert ra == rb, f"records differ at entry {k}"


def test_different_seeds_give_different_episodes():
    env = formation_env.parallel_env("tetrahedron")
    env.reset(seed=0)
    s0 = env.state()
    env.reset(seed=1)
    s1 = env.state()
    env.reset(seed=0)
    assert not np.array_equal(s0, s1)
    assert np.array_equal(env.state(), s0)
    # and the episodes (not only the initial states) differ under the same actions
    def make():
        return formation_env.parallel_env("tetrahedron", action_mode="residual")

    a = record(make(), 30, action_seed=1, first_seed=0)
    b = record(make(), 30, action_seed=1, first_seed=1)
    assert all(ra != rb for ra, rb in zip(a[:30], b[:30], strict=True))


def test_unseeded_envs_differ():
    """Envs reset without a seed draw fresh OS entropy, not a shared global state."""
    e1, e2 = formation_env.parallel_env("tetrahedron"), formation_env.parallel_env("tetrahedron")
    e1.reset()
    e2.reset()
    assert not np.array_equal(e1.state(), e2.state())


def test_spaces_are_stable_objects():
    env = formation_env.parallel_env("paper_tetrahedron", **OBS_BLOCKS)
    aec = formation_env.env("paper_tetrahedron")
    for agent in AGENTS:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert aec.observation_space(agent) is aec.observation_space(agent)
        assert aec.action_space(agent) is aec.action_space(agent)
        env.reset(seed=0)
        assert env.observation_space(agent) is env.observation_spaces[agent]
    assert env.observation_space("planar_0").shape == (14 + 3 + 2 + 1,)
    assert env.observation_space("free_0").shape == (15 + 3 + 3 + 1,)
    assert env.action_space("planar_0").shape == (2,)
    assert env.action_space("free_0").shape == (3,)
    assert len(env.obs_layout("free_0")) == env.observation_space("free_0").shape[0]
    with pytest.raises(ValueError, match=r"unknown agent 'nobody'.*planar_0"):
        env.observation_space("nobody")


def test_state_space_contains_state():
    env = formation_env.parallel_env("tetrahedron")
    env.reset(seed=0)
    assert env.state().shape == env.state_space.shape == (36,)
    assert env.state().dtype == np.float64
    assert env.state_space.contains(env.state())


# -------------------------------------------------------------------------------------------------
# Gymnasium and SB3 checkers, registry
@checker_warnings
@pytest.mark.parametrize("opts", [dict(), dict(action_mode="residual", frame="local",
                                               obs_noise=0.1, **OBS_BLOCKS)],
                         ids=["default", "residual-local-blocks"])
@pytest.mark.parametrize("scenario", ["paper_tetrahedron", "tetrahedron"])
def test_gymnasium_check_env(scenario, opts):
    from gymnasium.utils.env_checker import check_env

    env = formation_env.FormationGymEnv(scenario, **opts)
    assert env.unwrapped is env
    check_env(env, skip_render_check=True)


@checker_warnings
def test_sb3_check_env_on_registered_env():
    from stable_baselines3.common.env_checker import check_env

    env = gymnasium.make("formation_env/Tetrahedron-v1")
    check_env(env, warn=True)


FRESH_INTERPRETER = """
import json, sys
import gymnasium
assert "formation_env" not in sys.modules
env = gymnasium.make("formation_env:formation_env/PaperTetrahedron-v1")
obs, info = env.reset(seed=0)
obs2, r, term, trunc, info = env.step(env.action_space.sample())
print(json.dumps({"id": env.spec.id, "max_episode_steps": env.spec.max_episode_steps,
                  "obs": list(obs.shape), "imported": "formation_env" in sys.modules,
                  "entry": env.spec.entry_point, "reward": float(r)}))
"""


def test_make_with_module_prefix_in_fresh_interpreter():
    out = subprocess.run([sys.executable, "-c", FRESH_INTERPRETER], capture_output=True,
                         text=True, cwd=ROOT, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["imported"] and res["max_episode_steps"] == MAX_EPISODE_STEPS
    assert res["id"] == "formation_env/PaperTetrahedron-v1" and res["obs"] == [57]
    assert res["entry"] == "formation_env.envs.gym_env:FormationGymEnv"


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_every_registered_id(env_id):
    assert env_id.startswith("formation_env/")
    for full in (env_id, f"formation_env:{env_id}"):
        env = gymnasium.make(full)
        assert env.spec.max_episode_steps == MAX_EPISODE_STEPS == 600
        assert env.unwrapped.task.config.max_steps == 600
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        for _ in range(3):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            assert np.isfinite(obs).all() and np.isfinite(r)
        residual = "Residual-v" in env_id
        assert env.unwrapped.task.config.action_mode == ("residual" if residual else "force")
        env.close()


def test_time_limit_is_600_steps():
    env = gymnasium.make("formation_env/PaperTetrahedronResidual-v1")
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, np.float32)
    steps, term, trunc = 0, False, False
    while not (term or trunc):
        obs, r, term, trunc, info = env.step(a)
        steps += 1
    assert (steps, term, trunc, formation_env.reason_name(info["reason"])) == (600, False, True, "time_limit")


def test_make_kwargs_are_env_options():
    env = gymnasium.make("formation_env/PaperTetrahedron-v1", dt=0.01, frame="local")
    cfg = env.unwrapped.task.config
    assert (cfg.dt, cfg.frame) == (0.01, "local")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['not_an_option'\]"):
        gymnasium.make("formation_env/PaperTetrahedron-v1", not_an_option=1)


# -------------------------------------------------------------------------------------------------
# copies
def _copy_cases():
    par = formation_env.parallel_env("tetrahedron", frame="local", obs_noise=0.05,
                                     action_mode="residual", **OBS_BLOCKS)
    gym_env = formation_env.FormationGymEnv("tetrahedron", obs_noise=0.05, action_mode="residual")
    return {"parallel": par, "gym": gym_env}


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
@pytest.mark.parametrize("kind", ["parallel", "gym"])
def test_copy_mid_episode_continues_identically(kind, how):
    env = _copy_cases()[kind]
    rng = np.random.default_rng(0)
    env.reset(seed=5)

    def act(e, r):
        if kind == "parallel":
            return random_actions(e, r)
        return r.uniform(-1, 1, e.action_space.shape).astype(np.float32)

    for _ in range(20):
        env.step(act(env, rng))
    twin = pickle.loads(pickle.dumps(env)) if how == "pickle" else copy.deepcopy(env)
    assert np.array_equal(twin.state(), env.state())
    r1, r2 = np.random.default_rng(9), np.random.default_rng(9)
    for _ in range(50):
        out1, out2 = env.step(act(env, r1)), twin.step(act(twin, r2))
        assert canon(out1) == canon(out2)
        assert np.array_equal(env.state(), twin.state())
    # the copy is independent: stepping the original does not move the copy
    s = twin.state()
    env.step(act(env, r1))
    assert np.array_equal(twin.state(), s)


ONE_SPECIALISATION = """
import json, pickle
import numpy as np
import formation_env
from formation_env import compiled
env = formation_env.parallel_env("paper_tetrahedron", backend="numba")
env.reset(seed=0)
zero = {a: np.zeros(env.action_space(a).shape) for a in env.possible_agents}
env.step(zero)
def n_compiled():
    return [len(k.signatures) for k in (compiled.integrate, compiled.control_period)]
n_fresh = n_compiled()
twin = pickle.loads(pickle.dumps(env))
twin.reset(seed=0)
twin.step(zero)
print(json.dumps([n_fresh, n_compiled()]))
"""


def test_unpickled_env_reuses_the_compiled_kernel():
    """A pickled or deep-copied env (SubprocVecEnv, SuperSuit) must not compile again: the
    compiled loop keeps writable copies of the parameters, which survive pickling unchanged."""
    from formation_env import compiled

    if not compiled.available():
        pytest.skip("numba is not installed")
    out = subprocess.run([sys.executable, "-c", ONE_SPECIALISATION], capture_output=True,
                         text=True, cwd=ROOT, timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    n_fresh, n_after = json.loads(out.stdout.strip().splitlines()[-1])
    assert min(n_fresh) >= 1  # the integrator (reset) and the control period (step) ran
    assert n_after == n_fresh


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_render_rgb_array_and_pickle_after_render():
    env = formation_env.parallel_env("paper_tetrahedron", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(zero_actions(env))
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    assert frame.std() > 0  # not a blank canvas
    twin = pickle.loads(pickle.dumps(env))
    assert np.array_equal(twin.state(), env.state())
    assert twin.render().shape == frame.shape
    env.close()
    twin.close()
    with pytest.warns(UserWarning, match="render_mode=None"):
        formation_env.parallel_env().render()


# -------------------------------------------------------------------------------------------------
# bad input
MODES = pytest.mark.parametrize("mode", ["force", "residual"])


def _bad_cases():
    ok = {"planar_0": np.zeros(2, np.float32), "planar_1": np.zeros(2, np.float32),
          "planar_2": np.zeros(2, np.float32), "free_0": np.zeros(3, np.float32)}
    cases = {
        "nan": ({**ok, "planar_1": np.array([np.nan, 0.0])},
                r"agent 'planar_1': action must be finite, got \[nan, 0\.0\]"),
        "inf": ({**ok, "free_0": np.array([0.0, -np.inf, 0.0])},
                r"agent 'free_0': action must be finite, got \[0\.0, -inf, 0\.0\]"),
        "shape_long": ({**ok, "planar_0": np.zeros(3)},
                       r"agent 'planar_0': action must have shape \(2,\).*got shape \(3,\)"),
        "shape_2d": ({**ok, "free_0": np.zeros((1, 3))},
                     r"agent 'free_0': action must have shape \(3,\).*got shape \(1, 3\)"),
        "shape_scalar": ({**ok, "planar_2": 0.5},
                         r"agent 'planar_2': action must have shape \(2,\).*got shape \(\)"),
        "dtype_str": ({**ok, "planar_0": np.array(["a", "b"])},
                      r"agent 'planar_0': action must be a real numeric array of shape \(2,\)"
                      r".*got dtype <U1"),
        "dtype_complex": ({**ok, "free_0": np.array([1j, 0, 0])},
                          r"agent 'free_0': action must be a real numeric.*\(3,\).*got dtype complex"),
        "dtype_object": ({**ok, "planar_1": np.array([None, 0.0], dtype=object)},
                         r"agent 'planar_1': action must be a real numeric.*got dtype object"),
        "missing": ({k: v for k, v in ok.items() if k != "free_0"},
                    r"missing action\(s\) for agent\(s\) \['free_0'\]; every agent must act"),
        "unknown": ({**ok, "free_1": np.zeros(3)},
                    r"unknown agent\(s\) \['free_1'\]; the agents are \['planar_0'.*'free_0'\]"),
        "not_a_dict": ([v for v in ok.values()],
                       r"actions must be a dict \{agent: array\}, got list"),
        "array_not_dict": (np.zeros((4, 3)),
                           r"actions must be a dict \{agent: array\}, got ndarray"),
    }
    return cases


BAD = _bad_cases()


@MODES
@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_action_raises_and_leaves_env_unchanged(mode, case):
    actions, match = BAD[case]
    kw = dict(action_mode=mode, obs_noise=0.05, obs_time=True, max_steps=30)
    env = formation_env.parallel_env("tetrahedron", **kw)
    twin = formation_env.parallel_env("tetrahedron", **kw)
    rng1, rng2 = np.random.default_rng(3), np.random.default_rng(3)
    env.reset(seed=11)
    twin.reset(seed=11)
    def small(e, rng):
        return random_actions(e, rng, scale=0.3)

    for _ in range(5):
        env.step(small(env, rng1))
        twin.step(small(twin, rng2))
    before = env.state().copy()
    with pytest.raises(ValueError, match=match):
        env.step(actions)
    assert np.array_equal(env.state(), before)
    assert env.agents == AGENTS
    # the step counter did not move (time_left in the observation, the truncation step) and the
    # generator was not touched (same observation noise as the twin's)
    k = 5
    while twin.agents:
        out1, out2 = env.step(small(env, rng1)), twin.step(small(twin, rng2))
        k += 1
        assert canon(out1) == canon(out2)
    assert env.agents == []
    if out1[3]["planar_0"]:
        assert k == 30


@MODES
def test_out_of_range_is_clipped_with_one_warning_per_env(mode):
    """Clipped actions warn once per env, with a constant message (no warning-registry growth
    over a long run), and info['n_clipped'] counts the clipped agent actions of the episode."""
    env = formation_env.parallel_env("paper_tetrahedron", action_mode=mode)
    twin = formation_env.parallel_env("paper_tetrahedron", action_mode=mode)
    env.reset(seed=0)
    twin.reset(seed=0)
    big = {"planar_0": np.array([2.0, -3.0]), "planar_1": np.array([0.5, 1.5]),
           "planar_2": np.array([0.1, 0.2]), "free_0": np.array([-7, 0, 1])}  # int: also fine
    clipped = {a: np.clip(v, -1, 1) for a, v in big.items()}
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        for step in range(3):
            out = env.step(big)
            ref = twin.step(clipped)
            assert canon(out[:4]) == canon(ref[:4])
            assert out[4]["planar_2"]["n_clipped"] == 3 * (step + 1)  # planar_0, planar_1, free_0
        env.reset(seed=1)
        env.step(big)
    msgs = [str(x.message) for x in w if issubclass(x.category, UserWarning)]
    assert len(msgs) == 1 and "clipped" in msgs[0], msgs


def test_rejected_step_does_not_use_up_the_clip_warning():
    """A step rejected because of a later agent (free_0: NaN) neither warns about an earlier
    agent's out-of-range action nor uses up that agent's one warning."""
    env = formation_env.parallel_env("paper_tetrahedron")
    env.reset(seed=0)
    out_of_range = {**zero_actions(env), "planar_0": np.array([2.0, 0.0])}
    with warnings.catch_warnings(record=True) as rejected:
        warnings.simplefilter("always")
        with pytest.raises(ValueError, match="free_0"):
            env.step({**out_of_range, "free_0": np.array([np.nan, 0.0, 0.0])})
    with warnings.catch_warnings(record=True) as accepted:
        warnings.simplefilter("always")
        env.step(out_of_range)  # the first accepted out-of-range action warns, once
    assert rejected == []
    assert len(accepted) == 1 and "clipped" in str(accepted[0].message)


@MODES
def test_out_of_range_raises_when_asked(mode):
    env = formation_env.parallel_env("paper_tetrahedron", action_mode=mode,
                                     on_invalid_action="raise")
    env.reset(seed=0)
    before = env.state().copy()
    acts = {**zero_actions(env), "free_0": np.array([0.0, 1.5, 0.0])}
    with pytest.raises(ValueError, match=r"agent 'free_0': action must lie in \[-1, 1\], got "
                                         r"\[0\.0, 1\.5, 0\.0\]"):
        env.step(acts)
    assert np.array_equal(env.state(), before)
    env.step({**acts, "free_0": np.array([0.0, 1.0, -1.0])})  # the bounds themselves are fine


def test_step_before_reset_and_after_end_raises():
    env = formation_env.parallel_env("paper_tetrahedron", max_steps=2)
    with pytest.raises(RuntimeError, match=r"before reset\(\)"):
        env.step(zero_actions(env))
    with pytest.raises(RuntimeError, match=r"before reset\(\)"):
        env.state()
    env.reset(seed=0)
    env.step(zero_actions(env))
    *_, truncs, _ = env.step(zero_actions(env))
    assert all(truncs.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(zero_actions(env))
    env.reset()
    env.step(zero_actions(env))  # a reset makes it usable again
    gym_env = formation_env.FormationGymEnv("paper_tetrahedron")
    with pytest.raises(RuntimeError, match=r"before reset\(\)"):
        gym_env.step(np.zeros(9, np.float32))


def test_gym_env_bad_action():
    env = formation_env.FormationGymEnv("paper_tetrahedron")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(9,\).*got shape \(8,\)"):
        env.step(np.zeros(8))
    a = np.zeros(9)
    a[7] = np.nan
    with pytest.raises(ValueError, match=r"agent 'free_0': action must be finite"):
        env.step(a)


BAD_OPTIONS = {
    "unknown": (dict(not_an_option=1), r"unknown option\(s\) \['not_an_option'\]; valid options"),
    "dt_negative": (dict(dt=-0.1), r"dt must be a finite number in \(0, 10\], got -0\.1"),
    "dt_nan": (dict(dt=float("nan")), r"dt must be a finite number in \(0, 10\], got nan"),
    "frame": (dict(frame="body"), r"frame must be one of \('world', 'local'\), got 'body'"),
    "action_mode": (dict(action_mode="torque"), r"action_mode must be one of .*got 'torque'"),
    "substeps": (dict(substeps=0), r"substeps must be an integer in \[1, 1000\], got 0"),
    "reference": (dict(reference="zero"), r"reference must be .*got 'zero'"),
    "damping": (dict(damping="cubic"), r"damping must be None or one of .*got 'cubic'"),
    "on_invalid": (dict(on_invalid_action="ignore"), r"on_invalid_action must be .*got 'ignore'"),
    "u_sat": (dict(u_sat=0.0), r"u_sat must be a finite number in \(0, 1e\+06\], got 0\.0"),
    "mass_range": (dict(mass_range=(1.0, 0.5)),
                   r"mass_range must be None or a pair \(lo, hi\).*got \(1\.0, 0\.5\)"),
    "render_mode": (dict(render_mode="ascii"),
                    r"render_mode must be None or one of \('rgb_array', 'human'\), got 'ascii'"),
}


@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_bad_options_raise_value_error_naming_them(case):
    opts, match = BAD_OPTIONS[case]
    with pytest.raises(ValueError, match=match):
        formation_env.parallel_env("paper_tetrahedron", **opts)


# -------------------------------------------------------------------------------------------------
# SuperSuit parameter sharing with SB3
@pytest.fixture(scope="module")
def sb3():
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)  # a tiny MLP on a shared machine: more threads only contend
    return PPO


def supersuit_vec_env(num_vec_envs=2, **opts):
    import supersuit as ss

    env = formation_env.parallel_env("tetrahedron", **opts)
    env = ss.pad_observations_v0(env)
    env = ss.pad_action_space_v0(env)
    env = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(env, num_vec_envs, num_cpus=0, base_class="stable_baselines3")


def test_supersuit_parameter_sharing_trains_with_ppo(sb3):
    venv = supersuit_vec_env(2, action_mode="residual", max_steps=40)
    assert venv.num_envs == 8
    assert venv.observation_space.shape == (15,) and venv.action_space.shape == (3,)
    model = sb3("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, device="cpu")
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    assert np.isfinite(model.rollout_buffer.rewards).all()
    venv.close()


def test_supersuit_concat_vec_env_cannot_be_seeded_upstream(sb3):
    """Known upstream failure (SuperSuit 3.11 + Gymnasium 1.x): ``PPO(seed=...)`` calls
    ``VecEnv.seed``; SuperSuit's SB3VecEnvWrapper forwards it to its ConcatVecEnv, a
    ``gymnasium.vector.VectorEnv``, which has no ``seed`` since Gymnasium 1.0. When this test
    fails, upstream has fixed it; then revisit formation_env.wrappers."""
    venv = supersuit_vec_env(2)
    with pytest.raises(AttributeError, match="'ConcatVecEnv' object has no attribute 'seed'"):
        sb3("MlpPolicy", venv, n_steps=32, batch_size=64, seed=0, device="cpu")
    # ... and even a working seed() would not reach the games: SB3VecEnvWrapper.reset() calls
    # ConcatVecEnv.reset() without one, and the copies are cloudpickled clones of one env that
    # share a random state, so unseeded copies play identical episodes.
    obs = venv.reset()
    assert np.array_equal(obs[:4], obs[4:8])
    venv.close()


def test_padded_env_matches_supersuit_padding():
    import supersuit as ss

    from formation_env.wrappers import PaddedParallelEnv

    ours = PaddedParallelEnv(formation_env.parallel_env("tetrahedron", obs_noise=0.01))
    theirs = ss.pad_action_space_v0(ss.pad_observations_v0(
        formation_env.parallel_env("tetrahedron", obs_noise=0.01)))
    for a in AGENTS:
        assert ours.observation_space(a) == theirs.observation_space(a)
        assert ours.action_space(a) == theirs.action_space(a)
        assert ours.observation_space(a) is ours.observation_space(a)
    o1, _ = ours.reset(seed=3)
    o2, _ = theirs.reset(seed=3)
    assert canon(o1) == canon(o2)
    rng = np.random.default_rng(0)
    for _ in range(40):
        acts = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in AGENTS}
        out1, out2 = ours.step(acts), theirs.step(acts)
        assert canon(out1[:4]) == canon(out2[:4])
        assert canon(out1[4]) == canon(out2[4])
    assert ours.state().shape == (36,) and ours.unwrapped.task is not None


def test_shared_policy_vec_env_api():
    from formation_env.wrappers import shared_policy_vec_env

    venv = shared_policy_vec_env(lambda: formation_env.parallel_env("tetrahedron", max_steps=5),
                                 num_vec_envs=3, seed=4)
    assert venv.num_envs == 12 and venv.observation_space.shape == (15,)
    assert venv.seed(10) == [10] * 4 + [11] * 4 + [12] * 4
    obs = venv.reset()
    again = shared_policy_vec_env(lambda: formation_env.parallel_env("tetrahedron"), 3)
    again.seed(10)
    assert np.array_equal(again.reset(), obs)  # game k was reset with seed 10 + k
    assert not np.array_equal(obs[0:4], obs[4:8])  # the games differ
    # a fresh game seeded with 11 equals the second game
    single = formation_env.parallel_env("tetrahedron")
    o, _ = single.reset(seed=11)
    assert np.array_equal(obs[4, :14], o["planar_0"]) and obs[4, 14] == 0.0
    assert np.array_equal(obs[7], o["free_0"])
    dones_seen = 0
    for _ in range(5):
        obs, rew, dones, infos = venv.step(np.zeros((12, 3), np.float32))
        dones_seen += dones.sum()
    assert dones.all() and dones_seen == 12
    assert all(i["TimeLimit.truncated"] and "terminal_observation" in i for i in infos)
    assert venv.get_attr("render_mode") == [None] * 12
    assert len(venv.env_method("state", indices=[0, 5])) == 2
    venv.close()


def _first_rollout(PPO, seed, scenario="tetrahedron"):
    from formation_env.wrappers import shared_policy_vec_env

    venv = shared_policy_vec_env(
        lambda: formation_env.parallel_env(scenario, action_mode="residual", max_steps=20), 2)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=seed, device="cpu")
    model.learn(total_timesteps=256)
    buf = model.rollout_buffer
    return [buf.observations.copy(), buf.actions.copy(), buf.rewards.copy(),
            buf.episode_starts.copy()]


def test_seeded_shared_policy_ppo_is_reproducible(sb3):
    a = _first_rollout(sb3, 0)
    b = _first_rollout(sb3, 0)
    c = _first_rollout(sb3, 1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])
    assert a[3][20:].any()  # the rollout crossed an automatic reset (20-step episodes)


# -------------------------------------------------------------------------------------------------
# examples (tiny budgets; each runs in < 30 s with its defaults)
def test_example_random_rollout(capsys):
    res = load_example("random_rollout").main(["--episodes", "2", "--max-steps", "30"])
    assert [r["steps"] for r in res] == [30, 30]
    assert "episode 1" in capsys.readouterr().out


def test_example_gymnasium_make():
    res = load_example("gymnasium_make").main(["--max-steps", "20"])
    assert res["zero action"]["steps"] == 20 and res["random action"]["steps"] == 20


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_example_policy_rollout_gif(tmp_path):
    import imageio.v3 as iio

    out = tmp_path / "sub" / "roll.gif"
    res = load_example("policy_rollout_gif").main([str(out), "--steps", "6", "--every", "3"])
    frames = iio.imread(out, index=None)
    assert res["frames"] == 3 and frames.shape == (3, 480, 480, 3)
    assert not np.array_equal(frames[0], frames[-1])


def test_example_parameter_sharing(sb3):
    res = load_example("parameter_sharing").main(
        ["--total-timesteps", "64", "--n-steps", "16", "--batch-size", "32", "--num-vec-envs",
         "1", "--max-steps", "10", "--n-epochs", "1"])
    assert res["timesteps"] >= 64 and np.isfinite(res["return_model"])
