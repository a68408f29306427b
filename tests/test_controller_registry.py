"""Controllers are a registry of small classes: adding one takes only the class and its
registration (``register_controller``); one without a compiled form runs on the numpy path."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import formation_env
from formation_env import compiled
from formation_env.core.controllers import (
    CONTROLLERS,
    Adaptive,
    AdaptiveZoh,
    CompiledForm,
    Controller,
    Gradient,
    IdaPbc,
    Pid,
    ZeroController,
    make_controller,
    register_controller,
)
from formation_env.core.presets import paper_tetrahedron
from formation_env.core.simulate import simulate
from formation_env.envs.task import EnvConfig, FormationTask

TOY = "toy-damping-injection"

needs_numba = pytest.mark.skipif(not compiled.available(), reason="numba not installed")


# -- the whole of a new controller: a class ----------------------------------------------------
@dataclass(frozen=True, eq=False)
class DampingInjection(Controller):
    """Pure damping injection u = -k_d v (no springs, no gravity compensation)."""

    k_d: float = 2.0
    name = TOY

    def __call__(self, q, v, theta=None, yaw=None):
        return -self.k_d * np.broadcast_to(v, np.broadcast_shapes(q.shape, v.shape)), None


@pytest.fixture
def toy():
    """... and its registration call (undone afterwards: the registry is process-wide)."""
    register_controller(DampingInjection)
    try:
        yield DampingInjection
    finally:
        CONTROLLERS.pop(TOY, None)


def _toy_warnings(record) -> list:
    return [w for w in record if TOY in str(w.message)]


# -- registry ----------------------------------------------------------------------------------
def test_builtin_controllers_are_registered_in_order_with_compiled_forms():
    assert list(CONTROLLERS) == ["ida-pbc", "adaptive", "gradient", "zero", "pid",
                                 "adaptive-zoh"]
    assert CONTROLLERS == {"ida-pbc": IdaPbc, "adaptive": Adaptive, "gradient": Gradient,
                           "zero": ZeroController, "pid": Pid, "adaptive-zoh": AdaptiveZoh}
    sc = paper_tetrahedron()
    for name, cls in CONTROLLERS.items():
        assert cls.name == name
        form = make_controller(name, sc.formation, sc.agents).compiled()
        if name in ("pid", "adaptive-zoh"):  # sampled-data designs: numpy code between periods
            assert form is None
        else:
            assert isinstance(form, CompiledForm), name
    assert not hasattr(compiled.loop, "CONTROLLER_CODE")


def test_compiled_forms_carry_the_parameters():
    sc = paper_tetrahedron()
    ad = make_controller("adaptive", sc.formation, sc.agents, gamma=2.5, regressor="linear")
    form = ad.compiled()
    assert form.kind == 2 and form.regressor == "linear"
    np.testing.assert_array_equal(form.gamma, np.full((4, 3), 2.5))
    gr = make_controller("gradient", sc.formation, sc.agents, k_v=3.0)
    np.testing.assert_array_equal(gr.compiled().k_v, np.full((4, 3), 3.0))
    assert make_controller("ida-pbc", sc.formation, sc.agents).compiled().kind == 1
    assert make_controller("zero", sc.formation, sc.agents).compiled().kind == 0


def test_make_controller_keeps_its_numbers():
    sc = paper_tetrahedron()
    ctrl = make_controller("adaptive", sc.formation, sc.agents, gamma=0.5)
    ref = Adaptive(sc.formation, sc.agents, gamma=0.5)
    rng = np.random.default_rng(0)
    q, v, th = (rng.standard_normal((2, 4, 3)) for _ in range(3))
    for a, b in zip(ctrl(q, v, th), ref(q, v, th), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match=r"controller must be one of \('ida-pbc', 'adaptive'"):
        make_controller("pd", sc.formation, sc.agents)


def test_register_rejects_a_nameless_class_and_a_taken_name():
    @dataclass(frozen=True, eq=False)
    class Nameless(Controller):
        pass

    with pytest.raises(ValueError, match="class attribute name"):
        register_controller(Nameless)

    @dataclass(frozen=True, eq=False)
    class Impostor(Controller):
        name = "adaptive"

    with pytest.raises(ValueError, match="already registered by Adaptive"):
        register_controller(Impostor)
    with pytest.raises(TypeError, match="Controller subclass"):
        register_controller(int)
    assert CONTROLLERS["adaptive"] is Adaptive
    assert register_controller(Adaptive) is Adaptive  # registering again is a no-op


# -- a controller without a compiled form ------------------------------------------------------
def test_toy_controller_is_picked_up_everywhere(toy):
    sc = paper_tetrahedron()
    assert CONTROLLERS[TOY] is toy
    assert isinstance(make_controller(TOY, sc.formation, sc.agents, k_d=1.0), toy)
    assert EnvConfig.make("tetrahedron", reference=TOY).reference == TOY
    from formation_env.cli import build_parser

    args = build_parser().parse_args(["simulate", "--controller", TOY])
    assert args.controller == TOY
    # nothing in the package names it: the class and its registration were all it took
    pkg = Path(formation_env.__file__).parent
    assert not [p for p in pkg.rglob("*.py") if TOY in p.read_text()]


@needs_numba
def test_toy_reference_runs_on_numpy_with_one_warning(toy):
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        env = formation_env.parallel_env("tetrahedron", action_mode="residual", reference=TOY)
        obs, infos = env.reset(seed=3)
        rng = np.random.default_rng(0)
        for _ in range(40):
            act = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
                   for a in env.agents}
            obs, rew, term, trunc, infos = env.step(act)
            assert all(np.all(np.isfinite(o)) for o in obs.values())
            assert all(np.isfinite(r) for r in rew.values())
            assert np.all(np.isfinite(env.state()))
            if not env.agents:
                env.reset(seed=4)
    toy_warns = _toy_warnings(record)
    assert len(toy_warns) == 1, [str(w.message) for w in record]
    msg = str(toy_warns[0].message)
    assert "reference=" in msg and "DampingInjection" in msg and "numpy" in msg
    assert env.task.use_numba is False
    # the embedded reference is the toy law: u_ref = -k_d v (world frame, true masses)
    v = env.momenta / env._batch.m[0][:, None]
    v[env.task.agents.planar, 2] = 0.0
    u_ref = env.reference_force()
    for i, a in enumerate(env.possible_agents):
        np.testing.assert_allclose(u_ref[a], -2.0 * v[i], rtol=1e-12, atol=1e-12)


def test_toy_reference_on_numpy_backend_is_silent(toy):
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        task = FormationTask(EnvConfig.make("tetrahedron", action_mode="residual",
                                            reference=TOY, backend="numpy"))
    assert not _toy_warnings(record)
    b = task.sample(np.random.default_rng(0), 3)
    tr = task.transition(b, np.zeros((3, task.n_agents, 3)))
    assert np.all(np.isfinite(tr.summary.obs)) and np.all(np.isfinite(tr.rewards))


@needs_numba
def test_toy_reference_with_numba_backend_is_an_error_naming_it(toy):
    with pytest.raises(ValueError, match=rf"reference='{TOY}' \(DampingInjection\) has no "
                                         r"compiled form.*backend='numba'"):
        FormationTask(EnvConfig.make("tetrahedron", reference=TOY, backend="numba"))
    sc = paper_tetrahedron()
    with pytest.raises(TypeError, match="no compiled form for controller DampingInjection"):
        compiled.CompiledLoop(sc.agents, sc.formation, make_controller(TOY, sc.formation,
                                                                      sc.agents))


@needs_numba
def test_simulate_runs_a_toy_controller_on_numpy_with_one_warning(toy):
    sc = paper_tetrahedron()
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        traj = simulate(sc, TOY, t_final=0.05, dt=1e-3, k_d=1.0)
    assert len(_toy_warnings(record)) == 1
    assert np.all(np.isfinite(traj.q))
    ref = simulate(sc, TOY, t_final=0.05, dt=1e-3, backend="numpy", k_d=1.0)
    np.testing.assert_array_equal(traj.q, ref.q)
    with pytest.raises(ValueError, match=rf"controller='{TOY}'.*backend='numba'"):
        simulate(sc, TOY, t_final=0.05, dt=1e-3, backend="numba")
