"""Property tests (hypothesis): every vector view of the package against Gymnasium's own
``SyncVectorEnv`` over single envs, bit for bit, through random partial resets.

Each example starts from a full reset with a random seed, then runs a random script of steps
(random actions in [-1, 1]; in ``NEXT_STEP`` mode maybe NaN for the formations being autoreset,
whose actions are ignored) and resets by random (non-empty) masks with random seeds (None, an
int, or a list of ints and Nones), on an option set that draws random numbers (sensor noise,
dropout, a measured reference, observation and command delays, random masses, damping and
frames), in all three autoreset modes. Compared after every call: observations, rewards,
terminations, truncations, the true state of every formation, and in ``SAME_STEP`` mode the
final observations. Views: ``gymnasium.make_vec`` of a registered id (the native
``vector_entry_point``), :class:`FormationVectorEnv` itself (centralized and grouped) and the
Stable-Baselines3 adapter (no reset by mask: its partial resets are its autoresets, compared
with ``SAME_STEP``).

The envs are built once per (view, mode, option set) and reused: every example begins with a
full seeded reset, which leaves nothing of the one before.
"""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from formation_env.envs.vector import FormationVectorEnv
from formation_env.registration import ENV_IDS

B = 3  # formations
T = 3  # episode length: autoresets come every few steps
ENV_ID = "formation_env/Tetrahedron-v2"  # planar and free agents (both groups of the grouped view)
MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED)

OPTION_SETS = {
    "noise": dict(obs_noise=0.05),
    "dropout": dict(dropout=0.3, obs_noise=0.01),
    "measured": dict(reference_input="measured", action_mode="residual", obs_noise=0.05),
    "delays": dict(obs_delay=2, act_delay=1, obs_noise=0.05, obs_u_ref=True),
    "delayed_measured": dict(obs_delay=1, reference_input="measured", obs_u_ref=True,
                             dropout=0.2, action_mode="residual"),
    "plant": dict(mass_range=(0.5, 1.5), damping_range=(0.5, 2.0), frame="local",
                  obs_noise=0.02, actuator_tau=0.1),
    "numpy": dict(backend="numpy", obs_noise=0.05, dropout=0.2, reference_input="measured",
                  mass_range=(0.8, 1.2)),
    # strong forces and a wide collision distance: ~10% of the episodes end in a collision
    # within 3 steps, so formations also end apart from the time limit (SB3 autoresets a part)
    "collisions": dict(u_max=5000.0, collision_dist=1.2, obs_noise=0.05),
}
"""Option sets, each drawing random numbers at reset (initial state, masses, damping, frames)
and at every step (noise, dropout)."""

FUZZ = settings(deadline=None, suppress_health_check=list(HealthCheck), print_blob=True)


def _opts(name: str) -> dict:
    return {"max_steps": T, **OPTION_SETS[name]}


@functools.cache
def sync_env(mode: AutoresetMode, options: str):
    """Gymnasium's SyncVectorEnv over B single envs of ``ENV_ID``."""
    return gymnasium.make_vec(ENV_ID, num_envs=B, vectorization_mode="sync",
                              vector_kwargs={"autoreset_mode": mode}, max_episode_steps=T,
                              **_opts(options))


@functools.cache
def native_env(view: str, mode: AutoresetMode, options: str):
    if view == "make_vec":
        return gymnasium.make_vec(ENV_ID, num_envs=B, vectorization_mode="vector_entry_point",
                                  autoreset_mode=mode, max_episode_steps=T, **_opts(options))
    task, extra = ENV_IDS[ENV_ID]
    return FormationVectorEnv(B, task, view=view, autoreset_mode=mode,
                              **{**extra, **_opts(options)})


def true_states(sync) -> np.ndarray:
    return np.stack([e.unwrapped.state() for e in sync.envs])


class Converter:
    """Centralized arrays <-> the view's (the grouped view's Dict observations and actions)."""

    def __init__(self, env, sync):
        self.env = env.unwrapped
        self.grouped = getattr(self.env, "view", "centralized") == "grouped"
        single = sync.envs[0].unwrapped
        self.slices = single.action_slices

    def obs(self, flat: np.ndarray):
        return self.env._obs(flat) if self.grouped else flat

    def row(self, flat: np.ndarray):
        """One formation's observation (a final observation) in the view."""
        if not self.grouped:
            return flat
        return {k: v[0] for k, v in self.env._obs(flat[None]).items()}

    def action(self, flat: np.ndarray):
        if not self.grouped:
            return flat
        return {k: np.stack([flat[:, self.slices[i]] for i in idx], axis=1)
                for k, idx in self.env.groups.items()}


def assert_same(x, y, what: str) -> None:
    if isinstance(x, dict):
        assert set(x) == set(y), what
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=f"{what}[{k!r}]")
    else:
        np.testing.assert_array_equal(x, y, err_msg=what)


seeds = st.integers(0, 2**32)
reset_seeds = st.one_of(st.none(), seeds, st.lists(st.one_of(st.none(), seeds), min_size=B,
                                                   max_size=B))
masks = st.integers(1, 2**B - 1).map(lambda m: [bool(m >> b & 1) for b in range(B)])  # not empty
# a script: ("step", action seed, NaN actions where ignored) or ("reset", seed, mask)
ops = st.lists(st.one_of(st.tuples(st.just("step"), seeds, st.booleans()),
                         st.tuples(st.just("reset"), reset_seeds, masks)),
               min_size=4, max_size=16)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("view", ["make_vec", "centralized", "grouped"])
@settings(FUZZ, max_examples=40)
@given(options=st.sampled_from(sorted(OPTION_SETS)), seed=seeds, script=ops)
def test_partial_resets_equal_sync_vector_env(view, mode, options, seed, script):
    ours, ref = native_env(view, mode, options), sync_env(mode, options)
    conv = Converter(ours, ref)
    o1, _ = ours.reset(seed=seed)
    o2, _ = ref.reset(seed=seed)
    assert_same(o1, conv.obs(o2), "reset obs")
    done = np.zeros(B, dtype=bool)
    for k, op in enumerate(script):
        if op[0] == "reset" or (mode == AutoresetMode.DISABLED and done.any()):
            # (a done formation must be reset by mask before it steps in DISABLED mode)
            rseed, mask = (op[1], np.array(op[2])) if op[0] == "reset" else (None, done)
            mask = mask | done if mode == AutoresetMode.DISABLED else mask
            o1, _ = ours.reset(seed=rseed, options={"reset_mask": mask})
            o2, _ = ref.reset(seed=rseed, options={"reset_mask": mask.copy()})
            assert_same(o1, conv.obs(o2), f"obs after reset {k} (mask {mask}, seed {rseed})")
            done &= ~mask
            event("reset by mask" + (" with seeds" if rseed is not None else ""))
        else:
            flat = np.random.default_rng(op[1]).uniform(-1, 1, ref.action_space.shape)
            flat = flat.astype(np.float32)
            if mode == AutoresetMode.NEXT_STEP and op[2] and done.any():
                flat[done] = np.nan  # the actions of formations being autoreset are ignored
                event("NaN action of a formation being autoreset")
            s1, s2 = ours.step(conv.action(flat)), ref.step(flat)
            assert_same(s1[0], conv.obs(s2[0]), f"obs of step {k}")
            np.testing.assert_array_equal(s1[1], s2[1], err_msg=f"reward of step {k}")
            np.testing.assert_array_equal(s1[2], s2[2], err_msg=f"terminated of step {k}")
            # gymnasium.make's TimeLimit also truncates an episode that terminates at its last
            # step; the envs' own truncation excludes termination (terminated or truncated)
            np.testing.assert_array_equal(s1[3], s2[3] & ~s2[2], err_msg=f"truncated {k}")
            done = s1[2] | s1[3]
            if done.any() and not done.all():
                event("some formations done, not all")
            if mode == AutoresetMode.SAME_STEP and done.any():
                for b in np.flatnonzero(done):
                    assert_same(s1[4]["final_obs"][b], conv.row(s2[4]["final_obs"][b]),
                                f"final obs {b} of step {k}")
        np.testing.assert_array_equal(ours.unwrapped.state(), true_states(ref),
                                      err_msg=f"true state after {op[0]} {k}")


@functools.cache
def sb3_env(options: str):
    from formation_env.envs.sb3 import FormationVecEnv

    task, extra = ENV_IDS[ENV_ID]
    return FormationVecEnv(B, task, **{**extra, **_opts(options)})


@settings(FUZZ, max_examples=40)
@given(options=st.sampled_from(sorted(OPTION_SETS)), seed=seeds,
       script=st.lists(st.tuples(st.integers(0, 5), seeds, st.one_of(st.none(), seeds)),
                       min_size=4, max_size=24))
def test_sb3_autoresets_equal_sync_vector_env(options, seed, script):
    """The SB3 adapter's autoresets (the observation after a done is the next episode's first,
    the last one in ``terminal_observation``) and seeded or unseeded resets are SyncVectorEnv's
    in SAME_STEP mode."""
    pytest.importorskip("stable_baselines3")
    ours, ref = sb3_env(options), sync_env(AutoresetMode.SAME_STEP, options)
    ours.seed(seed)
    np.testing.assert_array_equal(ours.reset(), ref.reset(seed=seed)[0])
    for k, (kind, action_seed, reset_seed) in enumerate(script):
        if kind == 0:  # a reset (one in six: SB3 resets every formation)
            if reset_seed is not None:
                ours.seed(reset_seed)
            np.testing.assert_array_equal(ours.reset(), ref.reset(seed=reset_seed)[0],
                                          err_msg=f"reset {k}")
        else:
            a = np.random.default_rng(action_seed).uniform(-1, 1, ref.action_space.shape)
            a = a.astype(np.float32)
            obs, rew, dones, infos = ours.step(a)
            o2, r2, term, trunc, info2 = ref.step(a)
            np.testing.assert_array_equal(obs, o2, err_msg=f"obs of step {k}")
            np.testing.assert_array_equal(rew, r2.astype(np.float32), err_msg=f"reward {k}")
            np.testing.assert_array_equal(dones, term | trunc, err_msg=f"dones {k}")
            # (TimeLimit also truncates at the last step what terminates there: see above)
            if dones.any() and not dones.all():
                event("some formations autoreset, not all")
            for b in np.flatnonzero(dones):
                np.testing.assert_array_equal(infos[b]["terminal_observation"],
                                              info2["final_obs"][b], err_msg=f"final {b}")
                assert infos[b]["TimeLimit.truncated"] == bool(trunc[b] and not term[b])
        np.testing.assert_array_equal(ours.state(), true_states(ref), err_msg=f"state {k}")
