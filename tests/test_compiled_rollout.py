"""The whole-episode compiled rollout (``rollout(..., compiled=True)``) equals the Python loop.

For the plain runners (``zero`` and the privileged analytic controllers: a constant zero action
on the fused compiled period) :func:`formation_env.evaluation.rollout` runs every control period
of the episode in one compiled call (:func:`formation_env.compiled.period.rollout_periods`). Every
recorded array must have the bits of the Python loop (``compiled=False``), including episodes
that collide, blow up (the put-back of a non-finite state) or all end before ``t_final``.
Everything else silently takes the Python loop.
"""

from __future__ import annotations

import numpy as np
import pytest

from formation_env import compiled
from formation_env.envs.task import EnvConfig, FormationTask
from formation_env.evaluation import compiled_rollout_ok, make_runner, rollout, rollouts

pytestmark = pytest.mark.skipif(not compiled.available(), reason="numba not installed")

RUNNERS = ("zero", "adaptive", "ida-pbc", "gradient")
TASKS = (
    ("paper_tetrahedron", {}),
    ("tetrahedron", {}),  # random init, mass and damping ranges; ida-pbc blows up on some seeds
    ("triangle", {}),
    ("octahedron", {}),  # 12 edges: numpy's blocked sums
    ("tetrahedron", {"collision_dist": 0.8}),  # some seeds collide
    ("hexagon", {"frame": "local"}),  # frames turned
)


def assert_same(a, b):
    """Every output of two Episodes bit for bit (NaNs included)."""
    for name in ("seeds", "t", "max_err", "rms_err", "q_first"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        assert np.array_equal(np.ascontiguousarray(x).view(np.uint8),
                              np.ascontiguousarray(y).view(np.uint8)), name
    assert a.reason == b.reason
    assert a.label == b.label
    assert a.metrics.keys() == b.metrics.keys()
    for name in a.metrics:
        x, y = a.metrics[name], b.metrics[name]
        assert x.dtype == y.dtype, name
        assert np.array_equal(x.view(np.uint8), y.view(np.uint8)), name


def _task(runner, scenario, t_final=10.0):
    opts = dict(runner.options)
    opts["max_steps"] = int(round(t_final / EnvConfig.make(scenario, **opts).dt))
    return FormationTask(EnvConfig.make(scenario, **opts))


@pytest.mark.parametrize("n_seeds", [1, 3, 37])
@pytest.mark.parametrize("spec", RUNNERS)
@pytest.mark.parametrize(("scenario", "options"), TASKS,
                         ids=[f"{s}-{'-'.join(o) or 'default'}" for s, o in TASKS])
def test_compiled_rollout_equals_python_loop(scenario, options, spec, n_seeds):
    runner = make_runner(spec, options)
    assert compiled_rollout_ok(_task(runner, scenario), runner)
    seeds = range(100, 100 + n_seeds)
    fast = rollout(runner, scenario, seeds, 10.0, compiled=True)
    slow = rollout(make_runner(spec, options), scenario, seeds, 10.0, compiled=False)
    assert_same(fast, slow)
    assert_same(rollout(make_runner(spec, options), scenario, seeds, 10.0), fast)  # automatic


def test_outcomes_covered():
    """The cases above include collisions, put-back non-finite states and time limits, with
    episodes that end while others run and batches that all end early."""
    seen = {}
    for spec, scenario, options in (("ida-pbc", "tetrahedron", {}),
                                    ("zero", "tetrahedron", {"collision_dist": 0.8}),
                                    ("zero", "paper_tetrahedron", {})):
        ep = rollout(make_runner(spec, options), scenario, range(100, 137), 10.0, compiled=True)
        for r in set(ep.reason):
            seen[r] = seen.get(r, 0) + 1
        bad = np.array([r == "non_finite" for r in ep.reason])
        # a put-back episode records the summary of its restored (finite) state, as the
        # Python loop does
        assert np.isfinite(ep.max_err[:, bad]).all() and np.isfinite(ep.rms_err[:, bad]).all()
    assert {"collision", "non_finite", "time_limit"} <= set(seen)
    # paper_tetrahedron with no force: every (identical) episode falls into a collision
    ep = rollout(make_runner("zero", {}), "paper_tetrahedron", range(3), 10.0, compiled=True)
    assert ep.reason == ["collision"] * 3
    assert (ep.max_err[-1] == ep.max_err[-2]).all()


def test_threaded_batch():
    """A batch large enough to be split over threads (rows, lanes and slices mixed)."""
    seeds = range(300)
    fast = rollout(make_runner("ida-pbc", {}), "tetrahedron", seeds, 5.0, compiled=True)
    slow = rollout(make_runner("ida-pbc", {}), "tetrahedron", seeds, 5.0, compiled=False)
    assert_same(fast, slow)
    assert "non_finite" in fast.reason and "time_limit" in fast.reason


INELIGIBLE = (
    ("adaptive", "hard_tetrahedron", {}),  # obs_noise: the sensor model draws
    ("sampled:adaptive", "tetrahedron", {}),  # reference_input="measured"
    ("policy:gradient", "tetrahedron", {}),  # a distributed policy acts from Python
    ("adaptive", "tetrahedron", {"actuator_tau": 0.1}),
    ("adaptive", "tetrahedron", {"act_delay": 1}),
    ("adaptive", "tetrahedron", {"obs_delay": 1}),
    ("adaptive", "tetrahedron", {"obs_u_ref": True}),
    ("adaptive", "tetrahedron", {"dropout": 0.2}),
    ("adaptive", "tetrahedron", {"effort_coef": 0.1}),
    ("adaptive", "tetrahedron", {"reward": "quadratic"}),
    ("zero", "tetrahedron", {"backend": "numpy"}),
)


@pytest.mark.parametrize(("spec", "scenario", "options"), INELIGIBLE,
                         ids=[f"{s}-{t}-{'-'.join(o) or 'default'}" for s, t, o in INELIGIBLE])
def test_ineligible_runs_the_python_loop(spec, scenario, options, monkeypatch):
    runner = make_runner(spec, options)
    assert not compiled_rollout_ok(_task(runner, scenario, 3.0), runner)
    with pytest.raises(ValueError, match="compiled=True"):
        rollout(runner, scenario, range(3), 3.0, compiled=True)
    want = rollout(make_runner(spec, options), scenario, range(3), 3.0, compiled=False)

    def fail(*args, **kwargs):
        raise AssertionError("the compiled rollout ran")

    monkeypatch.setattr(rollouts, "_compiled_periods", fail)
    got = rollout(make_runner(spec, options), scenario, range(3), 3.0)  # silently Python
    assert_same(got, want)
    assert np.isfinite(got.max_err).all()


def test_subclassed_runner_is_not_constant():
    """A Runner subclass with its own act (whatever its kind says) acts from Python."""
    class Half(rollouts.Runner):
        def act(self, task, observations):
            return np.full((observations[0].shape[0], task.n_agents, 3), 0.5)

    base = make_runner("adaptive", {})
    runner = Half("half", "half", base.options)
    assert runner.kind == "constant"
    assert not compiled_rollout_ok(_task(runner, "tetrahedron"), runner)
    ep = rollout(runner, "tetrahedron", range(2), 2.0)
    assert not np.array_equal(ep.max_err, rollout(base, "tetrahedron", range(2), 2.0).max_err)
