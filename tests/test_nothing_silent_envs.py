"""Regression tests of the env-side defects of issue 34 ("nothing silent, round two"); each
fails on the code before its fix.

1. a reset by mask with a seed reseeds only the masked formations, as Gymnasium's
   ``SyncVectorEnv`` does (it reseeded every formation: the others' noise and sampled
   reference diverged);
3. ``obs_delay`` with ``reference_input="measured"`` and ``obs_u_ref`` (a ``TypeError``);
10. a grouped Dict action with a non-string key, ``step()``/``state()`` after ``close()``, and
    an ignored NaN action of a formation being autoreset in ``NEXT_STEP`` mode.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import formation_env
from formation_env.core.dynamics import to_body
from formation_env.envs.gym_env import FormationGymEnv
from formation_env.envs.vector import FormationVectorEnv

BACKENDS = ("numba", "numpy")


# -------------------------------------------------------------------------------------------------
# 1. a reset by mask reseeds the masked formations only
def _partial_reset_rollout(env, steps: int = 5):
    env.reset(seed=0)
    env.reset(seed=100, options={"reset_mask": np.array([True, False])})
    zero = np.zeros(env.action_space.shape, np.float32)
    out = [env.step(zero)[0] for _ in range(steps)]
    return np.stack(out), env.unwrapped.state()


def test_reset_by_mask_with_a_seed_reseeds_only_the_masked_formations():
    """The issue's reproducer: formation 1 is outside the mask, so its generator continues
    (SyncVectorEnv resets only the masked envs, with seed + b); its observations (noise) and
    its true state (the reference sampled from them) equal SyncVectorEnv's."""
    kw = dict(num_envs=2, obs_noise=0.05, reference_input="measured")
    ours = gymnasium.make_vec("formation_env/TetrahedronResidual-v2",
                              vectorization_mode="vector_entry_point",
                              autoreset_mode="Disabled", **kw)
    ref = gymnasium.make_vec("formation_env/TetrahedronResidual-v2", vectorization_mode="sync",
                             vector_kwargs={"autoreset_mode": AutoresetMode.DISABLED}, **kw)
    obs1, state1 = _partial_reset_rollout(ours)
    ref.reset(seed=0)
    ref.reset(seed=100, options={"reset_mask": np.array([True, False])})
    zero = np.zeros(ref.action_space.shape, np.float32)
    obs2 = np.stack([ref.step(zero)[0] for _ in range(5)])
    state2 = np.stack([e.unwrapped.state() for e in ref.envs])
    np.testing.assert_array_equal(obs1, obs2)
    np.testing.assert_array_equal(state1, state2)


def test_reset_by_mask_keeps_the_other_formations_generators():
    """Formation 1's generator is the one it had before the reset by mask (it drew nothing in
    between), not a new one seeded with 101."""
    env = FormationVectorEnv(2, "triangle", autoreset_mode="Disabled", obs_noise=0.1)
    env.reset(seed=0)
    before = env.episodes.rngs[1].bit_generator.state
    _, info = env.reset(seed=100, options={"reset_mask": np.array([True, False])})
    assert env.episodes.rngs[1].bit_generator.state == before
    # the info masks mark the formations that were reset, as SyncVectorEnv's do
    np.testing.assert_array_equal(info["_reason"], [True, False])
    single = FormationGymEnv("triangle", obs_noise=0.1)
    o_single, _ = single.reset(seed=100)
    o, _ = env.reset(seed=[100, None], options={"reset_mask": np.array([True, False])})
    np.testing.assert_array_equal(o[0], o_single)


# -------------------------------------------------------------------------------------------------
# 3. obs_delay + a measured reference + the u_ref block
@pytest.mark.parametrize("backend", BACKENDS)
def test_delayed_observation_with_a_measured_reference_shows_the_applied_force(backend):
    """u_ref is the force the sampled reference applies over the next period, sampled from the
    delivered (delayed) observation: the next step's ``info["u_ref"]`` (the force at the start
    of the period) in the agent's frame."""
    env = formation_env.parallel_env("tetrahedron", obs_delay=1, reference_input="measured",
                                     obs_u_ref=True, frame="local", backend=backend)
    obs, _ = env.reset(seed=0)
    task = env.task
    agent, entry, col = task.layout.scatter("u_ref")
    rng = np.random.default_rng(1)
    for _ in range(4):
        flat = np.concatenate([obs[a] for a in env.possible_agents])
        shown = np.zeros((task.n_agents, 3))
        shown[agent, entry] = flat[col]
        yaw = env.yaw
        obs, _, _, _, infos = env.step({a: rng.uniform(-1, 1, env.action_space(a).shape)
                                        for a in env.possible_agents})
        applied = np.array([infos[a]["u_ref"] for a in env.possible_agents])  # world frame
        body = to_body(applied, yaw)
        mask = np.zeros((task.n_agents, 3), bool)
        mask[agent, entry] = True
        np.testing.assert_allclose(shown[mask], body[mask], rtol=1e-6, atol=1e-5)
        assert all(np.isfinite(o).all() for o in obs.values())


# -------------------------------------------------------------------------------------------------
# 10. messages
def test_grouped_action_with_a_non_string_key_is_a_value_error():
    env = FormationVectorEnv(2, "paper_tetrahedron", view="grouped")
    env.reset(seed=0)
    act = {"planar": np.zeros((2, 3, 2), np.float32), 0: np.zeros((2, 1, 3), np.float32)}
    with pytest.raises(ValueError, match=r"keys \['free', 'planar'\], got dict with keys "
                                         r"\['planar', 0\]"):
        env.step(act)


def _view(which: str):
    """One view of the triangle: ``(env, step, state, reset)``, each call a zero step, its
    state, a seeded reset."""
    if which == "parallel":
        env = formation_env.parallel_env("triangle")
        return (env, lambda: env.step({a: np.zeros(2) for a in env.possible_agents}), env.state,
                lambda: env.reset(seed=0))
    if which == "aec":  # (the AEC env steps its ParallelEnv at the last agent's turn only)
        env = formation_env.env("triangle")
        return env, lambda: env.step(np.zeros(2)), env.state, lambda: env.reset(seed=0)
    if which == "gymnasium":
        env = gymnasium.make("formation_env/Triangle-v2")
        return (env, lambda: env.step(np.zeros(6, np.float32)), env.unwrapped.state,
                lambda: env.reset(seed=0))
    if which == "vector":
        env = FormationVectorEnv(2, "triangle")
        return (env, lambda: env.step(np.zeros((2, 6), np.float32)), env.state,
                lambda: env.reset(seed=0))
    from formation_env.envs.sb3 import FormationVecEnv

    env = FormationVecEnv(2, "triangle", seed=0)
    return env, lambda: env.step(np.zeros((2, 6), np.float32)), env.state, env.reset


@pytest.mark.parametrize("which", ["parallel", "aec", "gymnasium", "vector", "sb3"])
def test_step_and_state_after_close_say_the_env_is_closed(which):
    env, step, state, reset = _view(which)
    reset()
    step()
    env.close()
    for call, what in ((step, "step"), (state, "state"), (reset, "reset")):
        with pytest.raises(RuntimeError, match=rf"{what}\(\) called after close\(\): the env "
                                               r"is closed"):
            call()
    env.close()  # twice is fine


@pytest.mark.parametrize("view", ["centralized", "grouped"])
def test_next_step_ignores_the_action_of_a_formation_being_autoreset(view):
    """In NEXT_STEP mode the step after a done resets that formation and ignores its action,
    as SyncVectorEnv does: a NaN (or out-of-range) action there is not an error, it is not
    counted as clipped, and the other formation steps as it would."""
    kw = dict(max_steps=2, on_invalid_action="raise")
    env = FormationVectorEnv(2, "paper_tetrahedron", view=view, **kw)
    twin = FormationVectorEnv(2, "paper_tetrahedron", view=view, **kw)
    env.reset(seed=0)
    twin.reset(seed=0)
    zero = env.action_space.sample()
    zero = ({k: np.zeros_like(v) for k, v in zero.items()} if view == "grouped"
            else np.zeros_like(zero))
    for e in (env, twin):  # formation 0 is truncated after the second step, 1 runs on
        e.step(zero)
        e.reset(options={"reset_mask": np.array([False, True])})
        out = e.step(zero)
    np.testing.assert_array_equal(out[3], [True, False])
    nan = ({k: np.where(np.arange(2)[:, None, None] == 0, np.nan, v) for k, v in zero.items()}
           if view == "grouped" else np.where(np.arange(2)[:, None] == 0, np.nan, zero))
    a, b = env.step(nan), twin.step(zero)
    for x, y in zip(a[:4], b[:4], strict=True):
        if isinstance(x, dict):
            for k in x:
                np.testing.assert_array_equal(x[k], y[k])
        else:
            np.testing.assert_array_equal(x, y)
    assert (a[4]["n_clipped"] == 0).all()
    # a NaN action of a formation that is not being reset is still rejected
    with pytest.raises(ValueError, match="env 0, agent .*: action must be finite"):
        env.step(nan)
