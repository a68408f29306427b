"""The vectorised integrator (episodes innermost, ``compiled.integrate_lanes``) has the bits of the
episode-by-episode one (``compiled.integrate_rows``).

Batches of at least ``compiled.LANES_MIN_BATCH`` episodes take the vectorised kernel, smaller
ones (the single envs, so the trajectory pins) the other: these tests hold the two to the same
numbers, kernel against kernel and through the envs (the pinned rollouts re-run on the
vectorised kernel, a threaded batch on both kernels).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from trajectory_pins import CASES, load, rollout_hash

from formation_env import compiled
from formation_env.core.controllers import make_controller
from formation_env.core.presets import make_scenario

pytestmark = pytest.mark.skipif(not compiled.available(), reason="numba not installed")


def assert_same_bits(x, y):
    """Equal bit for bit, except that a NaN may be any NaN (IEEE fixes no NaN payload and LLVM may
    swap the operands of a commutative operation)."""
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape and x.dtype == y.dtype
    nan = np.isnan(x)
    np.testing.assert_array_equal(nan, np.isnan(y))
    bits = f"i{x.itemsize}"
    assert np.array_equal(x[~nan].view(bits), y[~nan].view(bits)), \
        "the kernels differ beyond NaN payloads"


def _loops():
    """Compiled loops over every controller law, damping code, exponent and saturation."""
    rng = np.random.default_rng(1)
    for scen in ("paper_tetrahedron", "triangle", "octahedron"):  # 3D, planar, mixed sizes
        for damping in ("paper", "quadratic", "linear", "none"):
            sc = make_scenario(scen, damping=damping)
            for ctrl in ("ida-pbc", "adaptive", "gradient", "zero", None):
                ell = int(rng.choice([1, 2, 2, 3]))
                f = dataclasses.replace(sc.formation, ell=ell)
                c = None if ctrl is None else make_controller(ctrl, f, sc.agents)
                u_sat = None if rng.random() < 0.5 else 15.0
                yield compiled.CompiledLoop(sc.agents, f, c, u_sat)


def _args(rng, nb, n, rot, blow_up):
    q = rng.standard_normal((nb, n, 3)) * 3
    p = rng.standard_normal((nb, n, 3))
    th = rng.standard_normal((nb, n, 3))
    acc = rng.standard_normal((nb, 3))
    if nb > 3:
        q[1, 1] = q[1, 0]  # coincident agents (ell = 1: no direction)
    if blow_up and nb > 3:
        p[2, 0, 0] = np.nan
        q[3, 1, 1] = np.inf
    u = rng.standard_normal((nb, n, 3)) * 20
    u_lag = rng.standard_normal((nb, n, 3)) * 20
    m = rng.uniform(0.5, 2, (nb, n))
    c = rng.uniform(0.5, 2, (nb, n, 3))
    yaw = rng.uniform(-3, 3, (nb, n))
    cy, sy = (np.cos(yaw), np.sin(yaw)) if rot else (np.zeros((nb, n)), np.zeros((nb, n)))
    return (q, p, th, acc), (u, m, c, cy, sy), u_lag


def assert_kernels_agree(kernel_fns, state, inputs, u_lag, n_steps, method, apply, rot, inv_tau,
                         shared):
    """Run each integrator kernel on copies of ``state`` (h = 0.01) and hold every output
    (the state, then the first step's input, reference force and constraint force) to the
    first kernel's bits."""
    nb, n = state[0].shape[:2]
    out = []
    for kernel in kernel_fns:
        st = [x.copy() for x in state]
        first = (np.empty((nb, n, 3)), np.empty((nb, n, 3)), np.empty((nb, n)))
        kernel(*st, *inputs, *first, u_lag, n_steps, 0.01, method, apply, rot, inv_tau, *shared)
        out.append(st + list(first))
    for x, y in zip(*out, strict=True):
        assert_same_bits(x, y)


@pytest.mark.parametrize("nb", [1, 5, compiled.LANES, compiled.LANES + 1, 2 * compiled.LANES + 7])
def test_lanes_kernel_has_the_bits_of_the_rows_kernel(nb):
    rng = np.random.default_rng(nb)
    for loop in _loops():
        n = loop.n_agents
        shared = loop.packed[:-1]  # without lanes_min: the kernels' own arguments
        for _ in range(3):
            method, rot, apply = int(rng.integers(3)), bool(rng.integers(2)), bool(rng.integers(2))
            inv_tau = float(rng.choice([0.0, 10.0]))
            n_steps = int(rng.choice([0, 1, 3]))
            state, inputs, u_lag = _args(rng, nb, n, rot, blow_up=bool(rng.integers(2)))
            assert_kernels_agree((compiled.integrate_rows, compiled.integrate_lanes), state,
                                 inputs, u_lag, n_steps, method, apply, rot, inv_tau, shared)


def test_dispatch_by_batch_size():
    """``integrate`` picks the kernel by batch size (the threshold is a call argument)."""
    loop = next(_loops())
    n = loop.n_agents
    rng = np.random.default_rng(0)
    state, inputs, u_lag = _args(rng, 9, n, True, blow_up=False)
    out = []
    for lanes_min in (1, 10**9):
        st = [x.copy() for x in state]
        first = (np.empty((9, n, 3)), np.empty((9, n, 3)), np.empty((9, n)))
        compiled.integrate(*st, *inputs, *first, u_lag, 4, 0.01, 0, True, True, 0.0,
                          *loop.packed[:-1], lanes_min)
        out.append(st + list(first))
    for x, y in zip(*out, strict=True):
        assert_same_bits(x, y)
    assert loop.lanes_min == compiled.LANES_MIN_BATCH


# the pinned cases on the numba backend that differ in what the integrator computes
PINNED = ["tetrahedron/residual", "tetrahedron/hard_residual", "tetrahedron/local_noise_blocks",
          "tetrahedron/ida-pbc_euler", "tetrahedron/gradient_reward_terms", "triangle/force",
          "octahedron/residual", "paper_tetrahedron/paper_damping"]


@pytest.mark.parametrize("case", PINNED)
def test_pinned_rollouts_on_the_lanes_kernel(case, monkeypatch):
    """The 600-step pinned rollouts (one env) hash the same with every batch on the vectorised
    kernel."""
    monkeypatch.setattr(compiled.loop, "LANES_MIN_BATCH", 1)
    scenario, options = CASES[case]
    assert rollout_hash(scenario, options, "numba") == load()["numba"][case]


def test_threaded_batch_same_on_both_kernels(monkeypatch):
    """A batch split over threads (>= STEP_PARALLEL_MIN_BATCH) steps the same on both kernels."""
    from formation_env.envs.vector import FormationVectorEnv

    B = compiled.STEP_PARALLEL_MIN_BATCH + 2 * compiled.LANES + 3
    monkeypatch.setenv("FORMATION_ENV_THREADS", "2")
    runs = []
    for lanes_min in (compiled.LANES_MIN_BATCH, 10**9):
        monkeypatch.setattr(compiled.loop, "LANES_MIN_BATCH", lanes_min)
        env = FormationVectorEnv(B, "tetrahedron", action_mode="residual", max_steps=15,
                                 u_sat=50.0, obs_noise=0.01)
        assert env.task.loop.lanes_min == lanes_min
        out = [env.reset(seed=5)[0]]
        rng = np.random.default_rng(0)
        for _ in range(25):
            obs, r, term, trunc, info = env.step(
                rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            out += [obs, r, term, trunc, info["max_error"], env.state()]
        runs.append(out)
    for x, y in zip(*runs, strict=True):
        assert_same_bits(x, y) if np.asarray(x).dtype.kind == "f" else \
            np.testing.assert_array_equal(x, y)
