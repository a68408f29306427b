"""The paper's controllers as distributed policies: they reach the formation from their own
observations, equal the env's embedded reference force, and use nothing but their own observation.

Setting of the convergence tests: ``"force"`` mode holds each action over dt (zero-order hold),
and with the paper's stiff springs IDA-PBC needs dt <= 5 ms to be stable, so dt = 0.005,
substeps = 1, u_max = 2000 N (no saturation), quadratic damping, 30 s = 6000 steps.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import formation_env
from formation_env.policies import (
    AdaptivePolicy,
    GradientPolicy,
    IdaPbcPolicy,
    ZeroPolicy,
    make_policy,
)

FORCE_SETTING = dict(u_max=2000.0, dt=0.005, substeps=1, damping="quadratic", max_steps=6000)

# Policies read float32 observations: positions are rounded to ~|r| 2^-24 ~ 3e-7 m, and the
# spring force's stiffness is at most sum_k K_k (3 |z_k|^2 - d_k^2) ~ 1e3 N/m here, so the policy
# and the env's float64 reference agree to ~3e-4 N (measured: 1.6e-4 N).
FORCE_ATOL = 1e-3


def rotate(yaw: float, f: np.ndarray) -> np.ndarray:
    """Agent frame -> world frame (yaw about z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * f[0] - s * f[1], s * f[0] + c * f[1], f[2]])


def run_policy(cls, reference, frame="world", n_steps=None, check_forces=True, **opts):
    """Roll ``cls`` out; returns (final max |edge error|, steps, max force mismatch, reason).

    With ``check_forces`` the policy's force (turned to the world frame by env.yaw) is compared
    with ``env.reference_force()`` at every step, and the action applied is built from that same
    force (clip(force / u_max)), which is checked against ``policy.act`` every 50 steps.
    """
    opts = {**FORCE_SETTING, **opts, **({"max_steps": n_steps} if n_steps else {})}
    env = formation_env.parallel_env("paper_tetrahedron", reference=reference, frame=frame, **opts)
    policy = cls(env)
    obs, infos = env.reset(seed=0)
    policy.reset()
    nf = {a: env.action_space(a).shape[0] for a in env.possible_agents}
    u_max = env.config.u_max
    worst, steps = 0.0, 0
    while env.agents:
        if check_forces:
            forces = policy.forces(obs)
            ref = env.reference_force()
            yaw = env.yaw
            for i, a in enumerate(env.possible_agents):
                d = np.abs(rotate(yaw[i], forces[a])[: nf[a]] - ref[a][: nf[a]]).max()
                worst = max(worst, float(d))
            acts = {a: np.clip(forces[a][: nf[a]] / u_max, -1, 1).astype(np.float32)
                    for a in env.possible_agents}
            if steps % 50 == 0:
                want = policy.act(obs)
                assert all(np.array_equal(want[a], acts[a]) for a in acts)
        else:
            acts = policy.act(obs)
        obs, rew, terms, truncs, infos = env.step(acts)
        steps += 1
    err = max(float(np.abs(infos[a]["edge_errors"]).max()) for a in env.possible_agents)
    return err, steps, worst, formation_env.reason_name(infos["planar_0"]["reason"])


@functools.cache
def converged(name: str):
    cls, reference, opts = {
        "ida-pbc": (IdaPbcPolicy, "ida-pbc", {}),
        "gradient": (GradientPolicy, "gradient", {}),
        "adaptive": (AdaptivePolicy, "adaptive", {"obs_theta": True}),
    }[name]
    return run_policy(cls, reference, **opts)


@pytest.mark.parametrize("name", ["ida-pbc", "gradient", "adaptive"])
def test_policy_reaches_formation_and_equals_reference_force(name):
    err, steps, worst, reason = converged(name)
    assert (steps, reason) == (6000, "time_limit")
    assert err < 2e-3, err
    assert worst < FORCE_ATOL, worst


def test_zero_policy_does_not_reach_formation():
    err, steps, _, reason = run_policy(ZeroPolicy, "adaptive", check_forces=False)
    assert err > 1.0 or reason == "collision"


def test_adaptive_policy_without_obs_theta_integrates_its_own_estimate():
    """Without the estimate in the observation each agent integrates theta itself (explicit Euler
    at dt, from its own velocity), so its force drifts away from the env's continuous-time
    estimate's; it still reduces the formation error (it converges too, to ~2e-5 m in 30 s)."""
    env = formation_env.parallel_env("paper_tetrahedron", **{**FORCE_SETTING, "max_steps": 600})
    policy = AdaptivePolicy(env)
    obs, _ = env.reset(seed=0)
    worst = 0.0
    while env.agents:
        f, ref = policy.forces(obs), env.reference_force()
        worst = max(worst, max(np.abs(f[a] - ref[a])[:2].max() for a in env.possible_agents))
        obs, *_, infos = env.step(policy.act(obs))  # act() also advances the estimate
    err = max(float(np.abs(infos[a]["edge_errors"]).max()) for a in env.possible_agents)
    assert worst > 10 * FORCE_ATOL
    assert err < 0.5  # from 3.6 m at t = 0


@pytest.mark.parametrize("name", ["ida-pbc", "gradient", "adaptive"])
def test_policy_force_equals_reference_in_local_frame(name):
    """With ``frame="local"`` the policies compute in each agent's frame: turned by env.yaw, the
    force is the env's world-frame reference force."""
    cls = {"ida-pbc": IdaPbcPolicy, "gradient": GradientPolicy, "adaptive": AdaptivePolicy}[name]
    opts = {"obs_theta": True} if name == "adaptive" else {}
    _, steps, worst, _ = run_policy(cls, name, frame="local", n_steps=400, **opts)
    assert steps == 400 and worst < FORCE_ATOL


@pytest.mark.parametrize("name", ["zero", "gradient", "ida-pbc", "adaptive"])
def test_each_agent_acts_on_its_own_observation_only(name):
    env = formation_env.parallel_env("tetrahedron", frame="local", obs_theta=True, obs_u_ref=True,
                                     obs_time=True, u_max=2000.0)  # no clipping at 1
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    base = make_policy(name, env)
    f0, a0 = base.forces(obs), base.act(obs)
    for other in env.possible_agents:
        perturbed = dict(obs)
        perturbed[other] = obs[other] + rng.normal(0, 1, obs[other].shape).astype(np.float32)
        pol = make_policy(name, env)  # a fresh policy: no carried state
        f, acts = pol.forces(perturbed), pol.act(perturbed)
        for a in env.possible_agents:
            if a != other:
                assert np.array_equal(f[a], f0[a]) and np.array_equal(acts[a], a0[a]), (a, other)
        if name != "zero":
            assert not np.array_equal(f[other], f0[other])
            assert not np.array_equal(acts[other], a0[other])


def test_policies_need_force_mode():
    env = formation_env.parallel_env("paper_tetrahedron", action_mode="residual")
    for cls in (IdaPbcPolicy, AdaptivePolicy, GradientPolicy):
        with pytest.raises(ValueError, match=r"drives action_mode='force'.*'residual'"):
            cls(env)
    ZeroPolicy(env)  # the zero residual is the reference controller
    with pytest.raises(ValueError, match=r"policy must be one of .*got 'lqr'"):
        make_policy("lqr", env)


def test_policy_actions_are_valid_and_work_on_gym_env():
    """Actions are float32 in [-1, 1] (clipped force / u_max); policies accept a gym env too."""
    env = formation_env.parallel_env("paper_tetrahedron")  # u_max = 100: saturated at the start
    obs, _ = env.reset(seed=0)
    acts = IdaPbcPolicy(env).act(obs)
    for a in env.possible_agents:
        assert acts[a].dtype == np.float32 and env.action_space(a).contains(acts[a])
    assert max(np.abs(x).max() for x in acts.values()) == 1.0
    gym_env = formation_env.FormationGymEnv("paper_tetrahedron")
    assert IdaPbcPolicy(gym_env).names == env.possible_agents
