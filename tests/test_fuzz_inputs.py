"""Property tests (hypothesis) of the inputs that are not the envs' own: saved policies, the
command line's numeric arguments and the kernel cache.

- a saved MLP policy built from any weights (extreme ones too) is either refused at save and at
  load with one line naming the array, or acts finitely in [-1, 1]; ``evaluate`` never reports
  a NaN-acting policy as a run of collisions;
- every numeric CLI argument at 0, negative, huge, inf, NaN, many digits or deeply nested JSON
  is either accepted (exit 0) or refused with exit 2 and one line naming the argument, never a
  traceback (the runs are ``--seeds 1 --t-final 0.1``: tenths of a second each);
- a cache file of a specialised kernel truncated or garbled (numba's ``.nbi``/``.nbc``, the
  generated ``.py``) gives one warning and the generic kernels (the same numbers), and is
  repaired for the next process; it never crashes the step.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from formation_env.cli import main
from formation_env.compiled import specialise
from formation_env.envs.task import EnvConfig, FormationTask

FUZZ = settings(deadline=None, suppress_health_check=list(HealthCheck), print_blob=True)


def fuzz(n: int) -> settings:
    return settings(FUZZ, max_examples=n)


COMMANDS = ("_cmd_evaluate", "_cmd_simulate", "_cmd_reproduce", "_cmd_sweep", "_cmd_benchmark")


def cli(argv: list[str], run: bool = True) -> tuple[int, str]:
    """``formation-env argv`` in-process: (exit status, stderr); stdout is dropped. ``run=False``
    stops after the checks (every argument checked, the subcommand's work not done: a valid
    ``--t-final 1e5`` or ``--seeds 1000000`` would run for minutes)."""
    from unittest import mock

    from formation_env import cli as module

    err = io.StringIO()
    with contextlib.ExitStack() as stack:
        stack.enter_context(contextlib.redirect_stderr(err))
        stack.enter_context(contextlib.redirect_stdout(io.StringIO()))
        if not run:
            for name in COMMANDS:
                stack.enter_context(mock.patch.object(module, name, lambda args: 0))
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    return code, err.getvalue()


def refused_naming(code: int, err: str, flag: str) -> None:
    """Exit 2 and one line on stderr that names ``flag``, no traceback."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, (code, err)
    assert "Traceback" not in err and flag in lines[0], lines[0]


# --- saved MLP policies from any weights ---------------------------------------------------------

TASK = FormationTask(EnvConfig.make("tetrahedron"))
D, K = int(TASK.obs_total), int(np.sum(TASK.n_free))
HIDDEN = 4

EXTREMES = {  # per example, the kind of extreme entries its weights get
    "float32": [0.0, -0.0, 1e-45, 3.0e38, -3.0e38],  # finite as float32 (products may overflow)
    "float64": [3.5e38, -3.5e38, 1e300, -1e300],  # finite as float64 only
    "non-finite": [np.inf, -np.inf, np.nan],
}
EXTREMES["any"] = [x for v in EXTREMES.values() for x in v]


@st.composite
def weights(draw, shape, extremes):
    """float64 weights: mostly ordinary, up to three entries set to one of ``extremes``."""
    w = draw(hnp.arrays(np.float64, shape, elements=st.floats(-10, 10, allow_nan=False)))
    for _ in range(draw(st.integers(0, 3))):
        idx = tuple(draw(st.integers(0, n - 1)) for n in shape)
        w[idx] = draw(st.sampled_from(extremes))
    return w


def _layers(draw):
    extremes = EXTREMES[draw(st.sampled_from(sorted(EXTREMES)))]
    return [(draw(weights((D, HIDDEN), extremes)), draw(weights((HIDDEN,), extremes))),
            (draw(weights((HIDDEN, K), extremes)), draw(weights((K,), extremes)))]


def _float32_finite(layers) -> bool:
    with np.errstate(over="ignore"):
        return all(np.isfinite(np.asarray(x, np.float32)).all() for layer in layers for x in layer)


@given(data=st.data())
@fuzz(60)
def test_saved_policy_from_any_weights_is_refused_or_acts_finitely(data, tmp_path_factory):
    from formation_env.saved import load_policy, save_mlp_policy

    layers = _layers(data.draw)
    run = tmp_path_factory.mktemp("run")
    try:
        save_mlp_policy({"team": layers}, run / "p", task="tetrahedron", algo="ppo",
                        view="centralized")
    except ValueError as exc:
        assert not _float32_finite(layers), exc
        assert "network 'team' layer" in str(exc) and "team/" in str(exc)
        assert not (run / "p").exists()
        # written by hand (as float64), the loader refuses the same weights, naming the file
        _mlp_npz(run / "ok", layers)
        with pytest.raises(ValueError, match=r"policy.npz: network 'team' layer \d: team/\d/"):
            load_policy(run / "ok").load()
        return
    assert _float32_finite(layers)
    policy = load_policy(run / "p")
    obs = data.draw(hnp.arrays(np.float32, (3, D), elements=st.floats(-1e3, 1e3, width=32)))
    with np.errstate(all="ignore"):
        a = policy.act(obs)
    assert a.shape == (3, K)
    if np.isfinite(a).all():
        assert (np.abs(a) <= 1.0).all()
    else:  # finite float32 weights whose products overflow: evaluate refuses, naming the agent
        from formation_env.evaluation import PolicyError, finite_actions

        out = np.zeros((3, TASK.n_agents, 3))
        out[:, 0, :2] = a[:, :2]
        out[:, 1:, :] = np.nan  # whichever agent's action is not finite
        with pytest.raises(PolicyError, match="got a non-finite action"):
            finite_actions("p", TASK, out)


def _mlp_npz(run: Path, layers) -> None:
    """A valid MLP run whose policy.npz is then overwritten with ``layers`` as they are."""
    rng = np.random.default_rng(0)
    from formation_env.saved import save_mlp_policy

    ok = [(rng.normal(0, 0.3, w.shape), np.zeros(b.shape)) for w, b in layers]
    save_mlp_policy({"team": ok}, run, task="tetrahedron", algo="ppo", view="centralized")
    np.savez(run / "policy.npz", **{f"team/{i}/{k}": x for i, (w, b) in enumerate(layers)
                                    for k, x in (("W", w), ("b", b))})


@given(data=st.data())
@fuzz(20)
def test_evaluate_of_any_saved_policy_is_a_result_or_one_line(data, tmp_path_factory):
    """From the CLI: exit 0 with finite actions, or exit 2 naming --policies (never a run of
    NaN actions reported as collisions, exit 0)."""
    layers = _layers(data.draw)
    run = tmp_path_factory.mktemp("run")
    _mlp_npz(run / "p", layers)
    code, err = cli(["evaluate", "--scenario", "tetrahedron", "--policies", str(run / "p"),
                     "--seeds", "1", "--t-final", "0.1", "--no-plots", "--out-dir",
                     str(run / "out")])
    if code == 2:
        refused_naming(code, err, "--policies")
    else:
        assert code == 0 and _float32_finite(layers), err
        import csv

        with open(run / "out" / "episodes.csv") as fh:
            reasons = [r["reason"] for r in csv.DictReader(fh)]
        assert reasons and "non_finite" not in reasons


# --- every numeric CLI argument at its extremes --------------------------------------------------

EVAL = ["evaluate", "--policies", "zero", "--seeds", "1", "--t-final", "0.1", "--no-plots"]
NUMBERS = st.one_of(
    st.sampled_from(["0", "-0", "-1", "1e308", "-1e308", "1e-320", "inf", "-inf", "nan", "NaN",
                     "Infinity", "1" * 5000, "9" * 30, "-" + "9" * 30, "1e", "0x10", "1_0",
                     "", " ", "[1]", "[" * 2000 + "]" * 2000, "true", "null", "2**70"]),
    st.integers(-(2**80), 2**80).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)

# (subcommand argv before the flag, flag): every numeric argument of every subcommand that runs
# has (the work after the checks is not done: cli(..., run=False))
NUMERIC = [
    (EVAL, "--seeds"), (EVAL, "--seed-start"), (EVAL, "--tol"), (EVAL, "--t-final"),
    (["simulate", "--t-final", "0.1"], "--dt"), (["simulate", "--t-final", "0.1"], "--record-dt"),
    (["simulate", "--t-final", "0.1"], "--gamma"), (["simulate", "--t-final", "0.1"], "--theta0"),
    (["simulate", "--t-final", "0.1"], "--u-sat"), (["simulate"], "--t-final"),
    (["simulate", "--t-final", "0.1", "--scenario", "random_4"], "--seed"),
    (["reproduce", "--t-final", "0.1", "--dt", "0.2"], "--dt"),
    (["reproduce", "--dt", "1"], "--t-final"),
    (["benchmark", "--quick"], "--repeats"),
    (["sweep", "--axis", "obs_noise", "--policies", "zero", "--seeds", "1", "--t-final", "0.1",
      "--no-plots"], "--values"),
]
ENV_OPTIONS = ["dt", "substeps", "u_max", "u_sat", "obs_noise", "obs_delay", "dropout",
               "collision_dist", "init_noise", "max_steps", "gamma", "mass_range",
               "act_delay", "actuator_tau", "sense_radius", "effort_coef"]


@given(case=st.sampled_from(NUMERIC), value=NUMBERS)
@fuzz(200)
def test_every_numeric_argument_is_accepted_or_refused_naming_it(case, value, tmp_path_factory):
    head, flag = case
    out = tmp_path_factory.mktemp("out")
    where = {"evaluate": ["--out-dir", str(out)], "sweep": ["--out-dir", str(out)],
             "simulate": ["--out", str(out / "run.npz")], "reproduce": ["--out-dir", str(out)],
             "benchmark": []}[head[0]]
    code, err = cli([*head, *where, f"{flag}={value}"], run=False)
    if code != 0:
        refused_naming(code, err, flag)
    else:  # accepted: within its documented range
        assert ACCEPTS.get(flag, _positive)(_number(value)), (flag, value)


def _number(text: str):
    """``text`` as Python reads a number (an int if it is one), None if it is none."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            continue
    return None


def _finite(x) -> bool:
    return isinstance(x, int) or (isinstance(x, float) and math.isfinite(x))


def _positive(x) -> bool:
    return _finite(x) and x > 0


def _int_in(lo: int, hi: int):
    return lambda x: isinstance(x, int) and lo <= x <= hi


ACCEPTS = {"--seeds": _int_in(1, 2**20), "--seed-start": _int_in(0, 2**63 - 1),
           "--seed": _int_in(0, 2**64 - 1), "--repeats": _int_in(1, 100),
           "--theta0": _finite, "--values": lambda x: _finite(x) and x >= 0}
"""What each flag accepts as documented (the others: a finite number > 0)."""


@given(key=st.sampled_from(ENV_OPTIONS), value=NUMBERS)
@fuzz(150)
def test_every_env_option_in_set_is_accepted_or_refused_naming_it(key, value, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    code, err = cli([*EVAL, "--scenario", "tetrahedron", "--out-dir", str(out), "--set",
                     f"{key}={value}"], run=False)
    if code != 0:  # by --set, or by --t-final for a dt longer than twice the horizon
        refused_naming(code, err, "argument --t-final" if "argument --t-final" in err
                       else "argument --set")
        assert key in err, err


@given(depth=st.integers(9, 100_000), key=st.sampled_from(["mass_range", "dt", "u_sat"]),
       where=st.sampled_from(["--set", "model.json"]))
@fuzz(20)
def test_nested_json_is_refused_in_one_line(depth, key, where, tmp_path_factory):
    """Nested deeper than any option: refused, from --set or from a saved policy's model.json."""
    import json

    out = tmp_path_factory.mktemp("out")
    value = f"{'[' * depth}0.5{']' * depth}"
    if where == "--set":
        code, err = cli([*EVAL, "--out-dir", str(out), "--set", f"{key}={value}"], run=False)
        refused_naming(code, err, "argument --set")
        return
    _mlp_npz(out / "run", _ok_layers())
    meta = json.loads((out / "run" / "model.json").read_text())
    meta["env_options"][key] = "@"
    (out / "run" / "model.json").write_text(json.dumps(meta).replace('"@"', value))
    code, err = cli(["evaluate", "--scenario", "tetrahedron", "--policies", str(out / "run"),
                     "--seeds", "1", "--t-final", "0.1", "--no-plots", "--out-dir",
                     str(out / "ev")], run=False)
    refused_naming(code, err, "argument --policies")
    assert "model.json" in err


def _ok_layers():
    rng = np.random.default_rng(1)
    return [(rng.normal(0, 0.3, (D, HIDDEN)), np.zeros(HIDDEN)),
            (rng.normal(0, 0.3, (HIDDEN, K)), np.zeros(K))]


# --- cache files truncated or garbled ------------------------------------------------------------

OPTIONS = {"action_mode": "residual", "max_steps": 12}


def _first_step(nb: int = specialise.MIN_BATCH):
    from formation_env.envs.vector import FormationVectorEnv

    env = FormationVectorEnv(nb, "tetrahedron", **OPTIONS)
    env.reset(seed=4)
    obs = env.step(np.full(env.action_space.shape, 0.3, np.float32))[0]
    return env, obs


@pytest.fixture(scope="module")
def warm_entry():
    """(generated module, its first step's observations): tetrahedron's specialised kernel,
    compiled in the test run's cache (about 30 s the first time on a new cache, then loaded)."""
    os.environ.pop(specialise.ENV_VAR, None)
    env, obs = _first_step()
    mod = env.task.period.kernel._specialised
    assert mod, "the specialised kernel did not load from the test run's cache"
    return Path(mod.__file__), obs


@contextlib.contextmanager
def _cache_copy(module: Path):
    """A fresh cache directory holding ``module`` and its numba files (FORMATION_ENV_CACHE set to
    it, nothing loaded in this process)."""
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp)
        (cache / "__pycache__").mkdir()
        shutil.copy(module, cache / module.name)
        for f in (module.parent / "__pycache__").glob(f"{module.stem}.*.nb[ic]"):
            shutil.copy(f, cache / "__pycache__" / f.name)
        old, loaded = os.environ.get(specialise.CACHE_VAR), dict(specialise._LOADED)
        imported = sys.modules.get(module.stem)  # the test run's: numba's data files import it
        os.environ[specialise.CACHE_VAR] = str(cache)
        specialise._LOADED.clear()
        try:
            yield cache
        finally:
            specialise._LOADED.clear()
            specialise._LOADED.update(loaded)
            if imported is not None:
                sys.modules[module.stem] = imported
            if old is None:
                os.environ.pop(specialise.CACHE_VAR, None)
            else:
                os.environ[specialise.CACHE_VAR] = old


def _entry_files(cache: Path, module: Path) -> dict[str, list[Path]]:
    pyc = cache / "__pycache__"
    return {"py": [cache / module.name],
            "nbi": sorted(pyc.glob(f"{module.stem}.*.nbi")),
            "nbc": sorted(pyc.glob(f"{module.stem}.*.nbc"))}


def _step_warns_once_and_falls_back(cache: Path, ref: np.ndarray, *, or_reads_it=False) -> None:
    """The first step warns once and runs the generic kernels, the same numbers; with
    ``or_reads_it``, a file that numba still reads as before (a garbled byte it skips, e.g. a
    pickle opcode that pushes a value nobody pops) may also give the specialised kernel, with
    no warning and the same numbers."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env, obs = _first_step()
    msgs = [str(w.message) for w in caught if "specialised kernel" in str(w.message)]
    np.testing.assert_array_equal(obs, ref)  # the same numbers
    if or_reads_it and env.task.period.kernel._specialised:
        assert not msgs, msgs
        return
    assert len(msgs) == 1 and "CacheError" in msgs[0], [str(w.message) for w in caught]
    assert env.task.period.kernel._specialised is False  # the generic kernels


@pytest.mark.parametrize(("kind", "how"), [("nbi", "truncate"), ("nbc", "truncate"),
                                           ("py", "non-utf8"), ("py", "garble")])
def test_a_corrupt_cache_warns_once_and_falls_back(warm_entry, kind, how):
    """A truncated numba index/data file crashed the first step of a batch of 256 with
    UnpicklingError, a non-UTF-8 generated module with UnicodeDecodeError. Now: one warning,
    the generic kernels (the same numbers), and the entry repaired for the next process."""
    module, ref = warm_entry
    with _cache_copy(module) as cache:
        f = _entry_files(cache, module)[kind][0]
        data = f.read_bytes()
        f.write_bytes({"truncate": data[: len(data) // 2], "non-utf8": b"\xff\xfe" + data,
                       "garble": data.replace(b"def ", b"dfe ", 1)}[how])
        _step_warns_once_and_falls_back(cache, ref)
        # the module already imported from the test run's cache is still the one imported
        assert sys.modules[module.stem].__file__ == str(module)
        if kind == "py":
            assert f.read_bytes() == module.read_bytes()  # written again
        else:
            assert not f.exists()  # removed: numba compiles it again


@given(kind=st.sampled_from(["py", "nbi", "nbc"]), which=st.integers(0, 10),
       cut=st.floats(0.0, 0.999), junk=st.binary(min_size=1, max_size=64),
       how=st.sampled_from(["truncate", "replace", "prefix"]))
@fuzz(25)
def test_any_truncated_or_garbled_cache_file_warns_once(warm_entry, kind, which, cut, junk, how):
    module, ref = warm_entry
    with _cache_copy(module) as cache:
        files = _entry_files(cache, module)[kind]
        f = files[which % len(files)]
        data = f.read_bytes()
        bad = {"truncate": data[: int(cut * len(data))], "replace": junk,
               "prefix": junk + data[len(junk):]}[how]
        if bad == data:
            return
        f.write_bytes(bad)
        _step_warns_once_and_falls_back(cache, ref, or_reads_it=kind != "py" and how == "prefix")
