"""The Gymnasium vector env: same episodes as Gymnasium's SyncVectorEnv over single envs."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from formation_env.envs.gym_env import FormationGymEnv
from formation_env.envs.vector import FormationVectorEnv

MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP]


def test_make_vec_returns_the_native_vector_env():
    env = gymnasium.make_vec("formation_env/Tetrahedron-v2", num_envs=64,
                             vectorization_mode="vector_entry_point")
    assert isinstance(env.unwrapped, FormationVectorEnv) and env.num_envs == 64
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.unwrapped.task.config.max_steps == 600
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert obs.shape == (64, 57) and r.shape == term.shape == trunc.shape == (64,)
    assert env.observation_space.contains(obs)
    # make_vec without a mode also picks the vector entry point
    default = gymnasium.make_vec("formation_env/Triangle-v2", num_envs=2)
    assert isinstance(default.unwrapped, FormationVectorEnv)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("opts", [dict(), dict(obs_noise=0.05, frame="local",
                                               action_mode="residual")], ids=["plain", "noisy"])
def test_equals_gymnasium_sync_vector_env(mode, opts):
    """Bit for bit Gymnasium's own SyncVectorEnv over single envs, through autoresets."""
    B, kw = 4, dict(max_steps=20, **opts)
    ours = FormationVectorEnv(B, "tetrahedron", autoreset_mode=mode, **kw)
    ref = gymnasium.make_vec("formation_env/Tetrahedron-v2", num_envs=B, vectorization_mode="sync",
                             vector_kwargs={"autoreset_mode": mode}, max_episode_steps=20, **kw)
    o1, _ = ours.reset(seed=3)
    o2, _ = ref.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    dones = 0
    for _ in range(50):
        a = rng.uniform(-1, 1, ours.action_space.shape).astype(np.float32)
        s1, s2 = ours.step(a), ref.step(a)
        for x, y in zip(s1[:4], s2[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        done = s1[2] | s1[3]
        dones += int(done.sum())
        if mode == AutoresetMode.SAME_STEP and done.any():
            for b in np.flatnonzero(done):
                np.testing.assert_array_equal(s1[4]["final_obs"][b], s2[4]["final_obs"][b])
            assert np.array_equal(s1[4]["_final_obs"], done)
    assert dones >= B


def test_disabled_autoreset_resets_by_mask():
    env = FormationVectorEnv(3, "triangle", autoreset_mode="Disabled", max_steps=5,
                             init="random")
    single = FormationGymEnv("triangle", max_steps=5, init="random")
    obs, _ = env.reset(seed=0)
    single.reset(seed=0)
    zero = np.zeros(env.action_space.shape, np.float32)
    for _ in range(5):
        obs, r, term, trunc, info = env.step(zero)
        last = single.step(zero[0])[0]
    assert trunc.all() and (info["reason"] == 3).all()
    mask = np.array([True, False, False])
    new, _ = env.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(new[0], single.reset()[0])  # formation 0's next episode
    np.testing.assert_array_equal(new[1:], obs[1:])  # the others untouched
    np.testing.assert_array_equal(obs[0], last)
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": [1, 0, 0]})


@pytest.mark.parametrize("mode", [*MODES, AutoresetMode.DISABLED], ids=lambda m: m.value)
def test_returned_arrays_are_never_written_again(mode):
    """A step's observations are handed out without a copy: later steps and resets (autoreset,
    reset by mask, episodes of a partial step) must leave every array returned before as it was."""
    env = FormationVectorEnv(4, "triangle", autoreset_mode=mode, max_steps=3, init="random")
    held, kept = [], []

    def hold(*arrays):
        for x in arrays:
            if x is not None:
                held.append(x)
                kept.append(x.copy())  # as it was when returned

    hold(env.reset(seed=1)[0])
    rng = np.random.default_rng(0)
    for k in range(12):
        out = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        hold(out[0], *out[4].get("final_obs", []))
        if mode == AutoresetMode.DISABLED and (out[2] | out[3]).any():
            hold(env.reset(options={"reset_mask": out[2] | out[3]})[0])
        if k == 5:
            hold(env.reset(options={"reset_mask": np.array([True, False] * 2)})[0])
    assert len(held) > 13
    for x, y in zip(held, kept, strict=True):
        np.testing.assert_array_equal(x, y)
    # two steps never share their arrays
    a, b = held[-2], held[-1]
    assert not np.shares_memory(a, b)


def test_grouped_view_groups_agents_by_kind():
    env = FormationVectorEnv(2, "paper_tetrahedron", view="grouped")
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"planar", "free"}
    assert obs["planar"].shape == (2, 3, 14) and obs["free"].shape == (2, 1, 15)
    flat = FormationVectorEnv(2, "paper_tetrahedron")
    o, _ = flat.reset(seed=0)
    np.testing.assert_array_equal(obs["planar"][:, 0], o[:, :14])
    np.testing.assert_array_equal(obs["free"][:, 0], o[:, 42:])
    act = {"planar": np.zeros((2, 3, 2), np.float32), "free": np.zeros((2, 1, 3), np.float32)}
    obs, r, term, trunc, info = env.step(act)
    assert env.observation_space.contains(obs)
    assert info["agent_rewards"]["planar"].shape == (2, 3)
    with pytest.raises(ValueError, match="keys"):
        env.step({"planar": act["planar"]})


def test_bad_input_names_what_is_wrong():
    env = FormationVectorEnv(2, "paper_tetrahedron")
    with pytest.raises(RuntimeError, match=r"reset\(\)"):
        env.step(np.zeros((2, 9)))
    with pytest.raises(RuntimeError, match=r"reset\(\)"):
        env.state()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 9\)"):
        env.step(np.zeros((2, 8)))
    a = np.zeros((2, 9))
    a[1, 8] = np.nan
    with pytest.raises(ValueError, match="env 1, agent 'free_0': action must be finite"):
        env.step(a)
    with pytest.raises(ValueError, match="complex"):
        env.step(np.zeros((2, 9), complex))
    with pytest.raises(ValueError, match="autoreset_mode"):
        FormationVectorEnv(2, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="num_envs"):
        FormationVectorEnv(0)
