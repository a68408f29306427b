"""The kernels specialised to one task's structure (``compiled.specialise``) have the generic kernels'
bits, kernel against kernel and through the batched env and the evaluation harness; the switch
and the cache behave as documented.

Each structure compiles once (about 25 s on a new machine, then numba's disk cache), so the kernel
cases are few and chosen to cover every transformation: each controller law and none, the three
exponent paths, saturation, frames, the actuator lag, the three integrators, planar, free and
mixed agents, and the generic edge loop kept for large formations.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import textwrap

import numpy as np
import pytest
from test_soa import _args, assert_kernels_agree, assert_same_bits

from formation_env import compiled
from formation_env.compiled import specialise
from formation_env.core.controllers import make_controller
from formation_env.core.presets import make_scenario

pytestmark = pytest.mark.skipif(not compiled.available(), reason="numba not installed")

# (scenario, damping, controller, ell, u_sat, method, rot, apply, lagged, max_agents)
KERNEL_CASES = {
    "tetrahedron_adaptive_rk4": ("paper_tetrahedron", "quadratic", "adaptive", 2, None, 0, False,
                                 True, False, None),
    "triangle_idapbc_rk5_frames_lag_sat": ("triangle", "paper", "ida-pbc", 1, 15.0, 2, True,
                                           False, True, None),
    "octahedron_gradient_euler_ell3": ("octahedron", "linear", "gradient", 3, None, 1, True, True,
                                       False, None),
    "triangle_no_controller": ("triangle", "none", None, 2, 15.0, 0, False, True, False, None),
    "octahedron_generic_edges": ("octahedron", "paper", "adaptive", 2, None, 0, False, True,
                                 False, 0),
}


def _plan_like(loop, method, rot, apply, lagged):
    """A CompiledPeriod plan without an observer (what :func:`specialise.structure` reads)."""
    return compiled.PeriodPlan.build(
        loop.packed, n_steps=1, h=0.01, method=method, apply=apply, rot=rot,
        inv_tau=10.0 if lagged else 0.0, state_limit=0, collision_dist=0, max_steps=0,
        score=False, score_scale=None)


@pytest.mark.parametrize("case", list(KERNEL_CASES))
def test_specialised_lanes_kernel_has_the_generic_bits(case, monkeypatch):
    scen, damping, ctrl, ell, u_sat, method, rot, apply, lagged, max_agents = KERNEL_CASES[case]
    if max_agents is not None:
        monkeypatch.setattr(specialise, "MAX_AGENTS", max_agents)
    sc = make_scenario(scen, damping=damping)
    f = dataclasses.replace(sc.formation, ell=ell)
    c = None if ctrl is None else make_controller(ctrl, f, sc.agents)
    loop = compiled.CompiledLoop(sc.agents, f, c, u_sat)
    st = specialise.structure(_plan_like(loop, method, rot, apply, lagged))
    src = specialise.lanes_source(st)
    if ctrl is None:
        assert "_GRAD, l] +=" not in src and "= g0_0" not in src
    elif max_agents == 0:
        assert "F[k, 0, l] = coef * z0" in src
    else:
        assert "W[0, 0, _GRAD, l] = g0_0" in src and "F[k, 0, l]" not in src
    mod = specialise.load(st)
    n = loop.n_agents
    nb = 2 * compiled.LANES + 7  # a partial chunk of episodes too
    rng = np.random.default_rng(7)
    inv_tau = 10.0 if lagged else 0.0
    for trial in range(4):
        n_steps = (0, 1, 3, 2)[trial]
        state, inputs, u_lag = _args(rng, nb, n, rot, blow_up=trial % 2 == 1)
        assert_kernels_agree((compiled.integrate_lanes, mod.integrate_lanes), state, inputs,
                             u_lag, n_steps, method, apply, rot, inv_tau, loop.packed[:-1])


def _vec_run(monkeypatch, on: str, B: int):
    from formation_env.envs.vector import FormationVectorEnv

    monkeypatch.setenv(specialise.ENV_VAR, on)
    monkeypatch.setenv(compiled.THREADS_VAR, "2")  # a threaded step's driver is seen by the spy
    drivers = []
    real = compiled.run_claimed
    monkeypatch.setattr(compiled.dispatch, "run_claimed",
                        lambda driver, *a: drivers.append(driver) or real(driver, *a))
    env = FormationVectorEnv(B, "tetrahedron", action_mode="residual", max_steps=15, u_sat=50.0,
                             obs_noise=0.01)
    call = env.task.period.kernel
    fns = (*call.kernels_for(B), *call.claimed_for(B))
    picked = []  # the kernels a step on one thread asks for
    real_for = call.kernels_for
    monkeypatch.setattr(call, "kernels_for", lambda nb: picked.append(nb) or real_for(nb))
    out = [env.reset(seed=3)[0]]
    rng = np.random.default_rng(0)
    for _ in range(25):  # resets included (max_steps=15)
        obs, r, term, trunc, info = env.step(
            rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out += [obs, r, term, trunc, info["max_error"], env.state()]
    if B >= compiled.STEP_PARALLEL_MIN_BATCH:
        assert set(drivers) == {fns[2]}  # every step ran the driver of the module picked
    else:  # every step ran on this thread, the period of the module picked
        assert drivers == [] and len(picked) >= 20 and set(picked) == {B}  # (an autoreset)
    return fns, out


@pytest.mark.parametrize("threaded", [False, True])
def test_batched_env_steps_the_same_specialised(monkeypatch, threaded):
    B = (compiled.STEP_PARALLEL_MIN_BATCH if threaded else specialise.MIN_BATCH) + compiled.LANES + 5
    fns_on, on = _vec_run(monkeypatch, "1", B)
    fns_off, off = _vec_run(monkeypatch, "0", B)
    assert fns_off == (compiled.control_period, compiled.rollout_periods,
                       compiled.control_period_claimed, compiled.rollout_periods_claimed)
    assert fns_on[0] is not compiled.control_period
    for x, y in zip(on, off, strict=True):
        if np.asarray(x).dtype.kind == "f":
            assert_same_bits(x, y)
        else:
            np.testing.assert_array_equal(x, y)


def test_evaluation_rollout_the_same_specialised(monkeypatch):
    from formation_env.envs.task import EnvConfig
    from formation_env.evaluation import _task, make_runner, rollout

    runner = make_runner("adaptive", {})
    seeds = list(range(specialise.MIN_BATCH + 3))
    res = {}
    monkeypatch.setenv(compiled.THREADS_VAR, "2")
    drivers = []
    real = compiled.run_claimed
    monkeypatch.setattr(compiled.threads, "run_claimed",
                        lambda driver, *a: drivers.append(driver) or real(driver, *a))
    for on in ("1", "0"):
        monkeypatch.setenv(specialise.ENV_VAR, on)
        res[on] = rollout(runner, "paper_tetrahedron", seeds, 1.0, compiled=True)
    dt = EnvConfig.make("paper_tetrahedron", **runner.options).dt
    cfg = EnvConfig.make("paper_tetrahedron", **runner.options, max_steps=round(1.0 / dt))
    period = _task(cfg).period.kernel  # the task rollout() used
    # the specialised rollout ran with the switch on, the generic one with it off
    assert drivers == [period._specialised.rollout_periods_claimed,
                       compiled.rollout_periods_claimed]
    a, b = res["1"], res["0"]
    for x, y in ((a.max_err, b.max_err), (a.rms_err, b.rms_err), (a.q_first, b.q_first),
                 *((a.metrics[k], b.metrics[k]) for k in a.metrics)):
        assert_same_bits(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    assert a.reason == b.reason and sorted(a.metrics) == sorted(b.metrics)


@pytest.mark.parametrize("value, expected", [("0", False), ("off", False), (" No ", False),
                                             ("false", False), ("1", True), ("yes", True),
                                             ("ON", True)])
def test_switch(value, expected, monkeypatch, recwarn):
    monkeypatch.setenv(specialise.ENV_VAR, value)
    assert specialise.enabled() is expected
    assert not recwarn.list


def test_a_bad_switch_value_is_named_once(monkeypatch):
    monkeypatch.setenv(specialise.ENV_VAR, "flase")
    monkeypatch.setattr(specialise, "_warned", set())
    with pytest.warns(RuntimeWarning, match=r"FORMATION_ENV_SPECIALISE must be one of .*'flase'"):
        assert specialise.enabled() is True
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert specialise.enabled() is True  # once


def test_an_unwritable_cache_dir_falls_back_with_a_warning(tmp_path, monkeypatch):
    from formation_env.envs.task import EnvConfig, FormationTask

    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(specialise.CACHE_VAR, str(blocker / "sub"))
    monkeypatch.setenv(specialise.ENV_VAR, "1")
    monkeypatch.setattr(specialise, "_LOADED", {})  # nothing loaded before
    task = FormationTask(EnvConfig.make("square", frame="local"))  # a structure loaded nowhere
    with pytest.warns(RuntimeWarning, match=r"no specialised kernel.*NotADirectoryError.*"
                                            "FORMATION_ENV_CACHE to a writable directory"):
        fns = task.period.kernel.kernels_for(specialise.MIN_BATCH)
    assert fns == (compiled.control_period, compiled.rollout_periods)
    assert task.period.kernel._specialised is False


def test_small_batches_keep_the_generic_kernels(monkeypatch):
    from formation_env.envs.task import EnvConfig, FormationTask

    monkeypatch.setenv(specialise.ENV_VAR, "1")
    task = FormationTask(EnvConfig.make("triangle"))
    assert task.period.kernel.kernels_for(specialise.MIN_BATCH - 1) == (
        compiled.control_period, compiled.rollout_periods)
    assert task.period.kernel._specialised is None  # nothing generated


def test_modules_are_written_to_the_cache_dir_by_content(tmp_path, monkeypatch):
    monkeypatch.setenv(specialise.CACHE_VAR, str(tmp_path))
    assert specialise.cache_dir() == tmp_path
    sc = make_scenario("triangle", damping="quadratic")
    loop = compiled.CompiledLoop(sc.agents, sc.formation,
                                make_controller("adaptive", sc.formation, sc.agents), None)
    st = specialise.structure(_plan_like(loop, 0, False, True, False))
    mod = specialise.load(st)  # imported, not compiled (numba compiles at the first call)
    assert specialise.load(st) is mod
    files = sorted(tmp_path.glob("formation_env_specialised_*.py"))
    assert len(files) == 1 and files[0].read_text() == specialise.module_source(st)
    assert repr(st) in files[0].read_text()
    other = specialise.structure(_plan_like(loop, 2, False, True, False))
    specialise.load(other)
    assert len(list(tmp_path.glob("formation_env_specialised_*.py"))) == 2


def test_a_changed_generic_kernel_is_named():
    """A node the rewrite needs and does not find (or finds twice) is named."""
    import ast

    tree = ast.parse("def f(inv_tau):\n    x = 1\n")
    with pytest.raises(specialise.GenerationError, match="the generic kernel changed; the "
                       "assignment of lagged found 0 times, expected 1"):
        specialise._splice(tree, lambda s: isinstance(s, ast.Assign)
                           and specialise._same(s.targets[0], "lagged"), lambda s: [],
                           "the assignment of lagged")


def test_rewrite_reads_the_kernels_structure_not_their_text():
    """The rewrite matches syntax trees: a statement written with other spacing, line breaks
    or comments is the same statement."""
    import ast

    (stmt,) = ast.parse("W[a,0,_GRAD,l]=(\n    0.0)  # zeroed\n").body
    assert specialise._same(stmt, "W[a, 0, _GRAD, l] = 0.0")
    assert not specialise._same(stmt, "W[a, 1, _GRAD, l] = 0.0")


def test_alternating_kinds_keep_one_agent_loop():
    sc = make_scenario("triangle", damping="quadratic")
    loop = compiled.CompiledLoop(sc.agents, sc.formation,
                                make_controller("adaptive", sc.formation, sc.agents), None)
    st = specialise.structure(_plan_like(loop, 0, False, True, False))
    alternating = st._replace(planar=(True, False) * (specialise.MAX_RUNS // 2 + 1))
    assert "pl = planar[a]" in specialise.lanes_source(alternating)
    assert "pl = planar[a]" not in specialise.lanes_source(st)  # one run: split


def test_formations_off_the_lanes_kernel_are_not_specialised(monkeypatch):
    from formation_env.envs.task import EnvConfig, FormationTask

    monkeypatch.setenv(specialise.ENV_VAR, "1")
    task = FormationTask(EnvConfig.make(f"random_{compiled.LANES_MAX_AGENTS + 2}"))
    assert task.loop.lanes_min > 10**6
    assert task.period.kernel.kernels_for(10**4) == (compiled.control_period,
                                                     compiled.rollout_periods)
    assert task.period.kernel._specialised is None


def test_a_large_batch_env_still_pickles(monkeypatch):
    import pickle

    from formation_env.envs.vector import FormationVectorEnv

    monkeypatch.setenv(specialise.ENV_VAR, "1")
    B = specialise.MIN_BATCH + 1
    env = FormationVectorEnv(B, "tetrahedron", action_mode="residual", max_steps=15, u_sat=50.0,
                             obs_noise=0.01)  # the structure of the env test above
    env.reset(seed=1)
    a = np.zeros(env.action_space.shape, np.float32)
    env.step(a)
    assert env.task.period.kernel._specialised  # loaded
    copy = pickle.loads(pickle.dumps(env))
    assert copy.task.period.kernel._specialised is None
    np.testing.assert_array_equal(copy.step(a)[0], env.step(a)[0])


def _kernels_script():
    import runpy
    from pathlib import Path

    return runpy.run_path(str(Path(__file__).parents[1] / "benchmarks" / "kernels.py"),
                          run_name="kernels_benchmark")


def test_kernels_benchmark_runs_and_finds_the_same_bits(capsys):
    main = _kernels_script()["main"]
    assert main(["--batch", str(specialise.MIN_BATCH), "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    rows = [ln for ln in out.splitlines() if ln.startswith("| rk")]
    assert len(rows) == 2 and all(ln.endswith("| yes |") for ln in rows), out
    assert "FormationVectorEnv.step" in out


@pytest.mark.parametrize("argv, name", [(["--batch", "10"], "--batch"),
                                        (["--rounds", "0"], "--rounds"),
                                        (["--task", "nope"], "--task")])
def test_kernels_benchmark_names_a_bad_argument(argv, name, capsys):
    main = _kernels_script()["main"]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert name in err and "got" in err


# (scenario, options, ell): the observation pass written out, against observe_batch
OBSERVE_CASES = {
    "tetrahedron_adaptive": ("paper_tetrahedron", {}, None),
    "triangle_frames_noise_idapbc": ("triangle", {"frame": "local", "obs_noise": 0.01,
                                                  "reference": "ida-pbc"}, None),
    "octahedron_ell3_sensing": ("octahedron", {"sense_radius": 3.0, "dropout": 0.2}, 3),
    "hexagon_ell1_gradient": ("hexagon", {"reference": "gradient"}, 1),
}


def _observe_fns(scenario, options, ell):
    """The task's generic ``observe_batch`` arguments and the generated pass, compiled alone."""
    import numba

    from formation_env.envs.task import EnvConfig, FormationTask

    sc = make_scenario(scenario)
    if ell is not None:
        sc = dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, ell=ell))
    task = FormationTask(EnvConfig.make(sc, action_mode="residual", **options))
    plan = task.period.kernel.plan
    st = specialise.structure(plan)
    assert st.obs is not None and st.obs.ell == sc.formation.ell
    src = specialise.observe_source(st)
    assert "pair_start[" not in src and "v_col[" not in src  # the layout is literal
    ns = {k: v for mod in (compiled.jit, compiled.observe) for k, v in vars(mod).items()
          if not k.startswith("__")}
    ns["_njit"] = numba.njit  # no disk cache for an exec'd source
    exec(compile(src, "<observe_source>", "exec"), ns)
    return task, plan, ns["observe_batch"]


@pytest.mark.parametrize("case", list(OBSERVE_CASES))
def test_written_out_observation_pass_has_the_generic_bits(case):
    task, plan, written = _observe_fns(*OBSERVE_CASES[case])
    n, n_pairs, rot = task.n_agents, task.pair_i.size, plan.rot
    nb = 37
    rng = np.random.default_rng(11)
    # the constants too: gravity, gains, lengths and weights that round differently
    consts = [getattr(plan, f) for f in compiled.PeriodPlan._fields[22:]]
    assert compiled.PeriodPlan._fields[22] == "o_agent"
    for k in (1, 3, 6):  # agent_vec (g, gamma), pair_d, edge_val (d, K)
        consts[k] = rng.uniform(0.3, 3.0, consts[k].shape)
    for trial in range(3):
        (q, p, th, _), (_, m, c, cy, sy), _ = _args(rng, nb, n, rot, blow_up=trial > 0)
        if trial == 2:
            q[5] = np.nan  # every distance NaN: the smallest is NaN
            q[6, 0, 2] = -np.inf
        nv = rng.standard_normal((nb, n, 3)) * (trial != 1)  # zeros (and -0.0 entries) once
        nr = rng.standard_normal((nb, n_pairs, 3)) * (trial != 1)
        if trial == 1:
            p[7] = -0.0
        outs = []
        for fn in (compiled.observe_batch, written):
            out = (np.full((nb, task.obs_total), 7.0, np.float32), np.empty((nb, task.n_edges)),
                   np.empty((nb, 7)))
            fn(q, p, th, c, m, cy, sy, nv, nr, *out, rot, *consts)
            outs.append(out)
        for x, y in zip(*outs, strict=True):
            assert_same_bits(x, y)


OBSERVE_BATCH_TREE = "0243f191caafce30"
"""sha256 (16 hex digits) of the syntax tree of ``observe_batch`` (without its docstring)
that the written-out pass of ``specialise.observe_source`` was checked against."""


def test_observation_pass_template_was_checked_against_the_generic_pass():
    """The written-out observation pass is the specialiser's own template: the numbers of the
    generic pass are held to it by test_written_out_observation_pass_has_the_generic_bits, and
    this test names the template when ``observe_batch`` changes (its syntax tree: formatting,
    comments and docstrings do not count)."""
    import hashlib

    tree = specialise._dump(specialise._tree(compiled.observe_batch))
    digest = hashlib.sha256(tree.encode()).hexdigest()[:16]
    assert digest == OBSERVE_BATCH_TREE, (
        "observe_batch changed: check specialise._observe_blocks (the written-out pass) against "
        f"it, then set OBSERVE_BATCH_TREE = {digest!r}")


def test_fused_period_checks_the_generic_periods_test(monkeypatch):
    """period_lanes repeats control_period's finiteness test: a change of it stops the fusion."""
    _, plan, _ = _observe_fns("triangle", {}, None)
    st = specialise.structure(plan)
    assert "period_lanes(" in specialise.period_source(st)
    monkeypatch.setattr(specialise, "_PERIOD_TEST", "not stats[b, 5] <= state_limit")
    with pytest.raises(specialise.GenerationError, match="found 0 times"):
        specialise.period_source(st)


@pytest.mark.parametrize("case", ["square_frames_lag", "tetrahedron_sat_noise"])
def test_fused_period_runs_every_lane_and_stores_the_chunks_episodes(case):
    """The fused period's episode loops run over all LANES lanes (a constant trip count); only
    the stores (the first stage's forces, the outputs and the state) keep to the chunk's ``nl``
    episodes, and the loads put the last episode into the spare lanes. The numbers of a partial
    chunk are held to the generic period by test_fused_period_has_the_generic_bits."""
    task = period_task(case)
    noisy = task.config.obs_noise > 0
    st = specialise.structure(task.period.kernel.plan, noiseless=not noisy)
    src = specialise.period_lanes_source(st)
    per_episode = re.findall(r"for l in range\((\w+)\):\n\s+b = (.*)\n(.*)\n", src)
    stores = [after.strip() for bound, _, after in per_episode if bound == "nl"]
    loads = [index for bound, index, _ in per_episode if bound == "LANES"]
    assert [line.split("[")[0] for line in stores] == ["for a in range(n):", "obs"]
    assert loads == ["min(b0 + l, nb - 1)",  # a spare lane: the last one
                     *(["min(b0 + l, nb - 1)"] if noisy else [])]  # the noise
    assert src.count("range(nl)") == 2  # only those two loops
    # a store into a batch array from a loop over every lane is refused, naming the line
    planted = src.replace("                    W[0, 0, _KA, l] = ka0\n",
                          "                    W[0, 0, _KA, l] = ka0\n"
                          "                    obs[b, 0] = ka0\n", 1)
    assert planted != src
    with pytest.raises(specialise.GenerationError, match=r"obs\[b, 0\] = ka0"):
        specialise._check_lane_stores(planted)


def test_large_formations_keep_the_generic_observation_pass():
    from formation_env.envs.task import EnvConfig, FormationTask

    task = FormationTask(EnvConfig.make("random_12", action_mode="residual"))
    st = specialise.structure(task.period.kernel.plan)
    assert len(st.planar) > specialise.MAX_AGENTS
    assert "def observe_batch" not in specialise.module_source(st)
    small = specialise.structure(FormationTask(EnvConfig.make(
        "triangle", action_mode="residual")).period.kernel.plan)
    assert "def observe_batch" in specialise.module_source(small)



# (scenario, options, ell): the fused period (integration, observation from the lanes, put-back)
PERIOD_CASES = {
    "paper_tetrahedron": ("paper_tetrahedron", {}, None),
    "tetrahedron_sat_noise": ("tetrahedron", {"u_sat": 50.0, "obs_noise": 0.01}, None),
    "octahedron_frames_ell3_idapbc": ("octahedron", {"frame": "local", "reference": "ida-pbc",
                                                     "obs_noise": 0.02}, 3),
    # noiseless with frames and an actuator lag: the rows integrate_lanes loads only then
    "square_frames_lag": ("square", {"frame": "local", "actuator_tau": 0.2}, None),
    # the other integrators (rk5's stage helpers run over every lane too)
    # (small formations: each case compiles a module, ~1 min without a cache; rk5 x2 on
    # paper_tetrahedron is the module benchmarks/kernels.py's test compiles as well)
    "tetrahedron_rk5": ("paper_tetrahedron", {"method": "rk5", "substeps": 2}, None),
    "square_euler_noise": ("square", {"method": "euler", "obs_noise": 0.01}, None),
}


def _period_inputs(task, b, rng):
    """Every argument of ``control_period`` before the plan, for batch ``b`` (fresh outputs)."""
    nb, n = b.q.shape[:2]
    nv, nr, cy, sy = task.kernel_inputs(b, [rng] * nb if task.needs_rng else None)
    obs, err, stats = task.summary_arrays(nb)
    u = rng.uniform(-30, 30, (nb, n, 3))
    return [b.q.copy(), b.p.copy(), b.theta.copy(), b.acc.copy(), u, b.m, b.c, cy, sy,
            np.empty((nb, n, 3)), np.empty((nb, n, 3)), np.empty((nb, n)), b.u_lag, nv, nr,
            obs, err, stats, b.steps.copy(), np.empty(nb, np.int64), np.empty(nb, bool),
            np.empty(nb, bool), np.empty((nb, n))]


def period_task(case):
    """The task of ``PERIOD_CASES[case]``."""
    from formation_env.envs.task import EnvConfig, FormationTask

    scenario, options, ell = PERIOD_CASES[case]
    sc = scenario  # a task's name, or a preset with another exponent
    if ell is not None:
        sc = make_scenario(scenario)
        sc = dataclasses.replace(sc, formation=dataclasses.replace(sc.formation, ell=ell))
    return FormationTask(EnvConfig.make(sc, action_mode="residual", **options))


def troubled_batch(task, rng, nb, rows=None):
    """``nb`` sampled episodes moved off their start, at random step counts; with ``rows`` =
    (i, j, k, l): a NaN momentum in episode i, an inf position in j, an estimate beyond the state
    limit in k (put back) and two agents at one point in l (a collision)."""
    b = task.sample(rng, nb)
    b.q[...] += rng.standard_normal(b.q.shape) * 0.3
    b.p[...] = rng.standard_normal(b.p.shape)
    if rows is not None:
        i, j, k, l = rows
        b.p[i, 0, 0] = np.nan
        b.q[j, 1, 1] = np.inf
        b.theta[k, 2, 0] = 10 * task.period.kernel.plan.state_limit  # beyond state_limit: put back
        b.q[l, 0] = b.q[l, 1]  # a collision
    b.steps[:] = rng.integers(0, task.config.max_steps, nb)
    return b


@pytest.mark.parametrize("case", list(PERIOD_CASES))
def test_fused_period_has_the_generic_bits(case):
    """The specialised control period (observation from the integrator's lanes, the state of a
    blown-up episode never written back) against the generic one, on a batch with a partial
    chunk, non-finite and too large states, and a batch below ``lanes_min`` (the generic path)."""
    task = period_task(case)
    plan = task.period.kernel.plan
    noiseless = task.period.kernel.noiseless
    assert noiseless == (task.config.obs_noise == 0)
    st = specialise.structure(plan, noiseless=noiseless)
    mod = specialise.load(st)
    fused = specialise.period_lanes_source(st)
    assert "period_lanes(" in specialise.module_source(st)
    # without noise the fused pass adds 0.0 (the zeros' value) instead of reading nv and nr
    assert ("nv[b, a, x]" in fused) == (not noiseless)
    rng = np.random.default_rng(5)
    big = 3 * compiled.LANES + 5  # three chunks and a partial one
    runs = [(big, (1, 2, 3, 4), plan[0]),  # trouble in the first chunk
            # ... in the partial one, whose last episode the spare lanes copy
            (big, (big - 1, big - 2, big - 3, big - 4), plan[0]),
            (2, None, plan[0]),  # below lanes_min: the generic path
            (big, (big - 1, 1, 2, 3), 0)]  # a period without integration steps
    for nb, rows, n_steps in runs:
        b = troubled_batch(task, rng, nb, rows)
        args = _period_inputs(task, b, rng)
        outs = []
        for fn in (compiled.control_period, mod.control_period):
            a = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
            fn(*a, n_steps, *plan[1:])
            outs.append(a)
        for x, y in zip(*outs, strict=True):
            if np.asarray(x).dtype.kind == "f":
                assert_same_bits(x, y)
            else:
                np.testing.assert_array_equal(x, y)
        if rows is not None:
            reason = outs[1][19]
            assert all(reason[r] == 2 for r in rows[:3])  # NaN, inf, too large
            np.testing.assert_array_equal(outs[1][0][rows[0]], b.q[rows[0]])  # put back


def conditional_lane_accesses(src: str) -> list[tuple[int, str]]:
    """(line, subscript) of every array element read or written under a condition (in an ``if``
    or a conditional expression) in an innermost loop over the lanes (``for l in range(...)``
    with no loop inside: the loops LLVM vectorises). LLVM turns such an access into a masked
    vector load or store, which AVX2 processors may run far more slowly than plain ones (AVX2's
    ``vmaskmovpd``: twice the period's time on an AMD Zen 3 core). A select between values
    read and computed unconditionally has the same numbers and needs no mask."""
    found = []
    for node in ast.walk(ast.parse(textwrap.dedent(src))):
        if not (isinstance(node, ast.For) and isinstance(node.target, ast.Name)
                and node.target.id == "l"):
            continue
        if any(isinstance(s, (ast.For, ast.While)) for n in node.body for s in ast.walk(n)):
            continue  # an outer loop: not vectorised over the lanes
        for n in node.body:
            for sub in ast.walk(n):
                if isinstance(sub, ast.If):
                    branches = sub.body + sub.orelse
                elif isinstance(sub, ast.IfExp):
                    branches = [sub.body, sub.orelse]
                else:
                    continue
                found += [(s.lineno, ast.unparse(s)) for br in branches for s in ast.walk(br)
                          if isinstance(s, ast.Subscript)]
    return sorted(set(found))


def test_lane_loops_access_memory_unconditionally(monkeypatch):
    """The generic lanes kernel, and every module generated for the kernel and period cases,
    read and write their lanes with no access under a condition (see
    :func:`conditional_lane_accesses`; the check itself is checked on a planted one)."""
    generic = inspect.getsource(compiled.integrate_lanes.py_func)
    assert conditional_lane_accesses(generic) == []
    sources = []
    for case in KERNEL_CASES:
        scen, damping, ctrl, ell, u_sat, method, rot, apply, lagged, max_agents = \
            KERNEL_CASES[case]
        sc = make_scenario(scen, damping=damping)
        f = dataclasses.replace(sc.formation, ell=ell)
        c = None if ctrl is None else make_controller(ctrl, f, sc.agents)
        loop = compiled.CompiledLoop(sc.agents, f, c, u_sat)
        with monkeypatch.context() as mp:
            if max_agents is not None:  # the generic springs kept
                mp.setattr(specialise, "MAX_AGENTS", max_agents)
            sources.append(specialise.module_source(
                specialise.structure(_plan_like(loop, method, rot, apply, lagged))))
    assert any("F[k, 0, l] = coef * z0" in src for src in sources)
    for case in PERIOD_CASES:
        task = period_task(case)
        sources.append(specialise.module_source(specialise.structure(
            task.period.kernel.plan, noiseless=task.period.kernel.noiseless)))
    for src in sources:
        assert "def period_lanes(" in src or "def integrate_lanes(" in src
        assert conditional_lane_accesses(src) == []
    planted = generic.replace("W[a, 0, _SQ, l] = v0 if fresh else old + wt * v0",
                              "W[a, 0, _SQ, l] = v0 if fresh else W[a, 0, _SQ, l] + wt * v0")
    assert planted != generic
    assert [x for _, x in conditional_lane_accesses(planted)] == ["W[a, 0, _SQ, l]"]
