"""Tests of the ``formation-env`` command line: ``simulate``, ``reproduce`` and bad input.

Plumbing tests use short horizons and coarse steps; one test checks that the default settings
reproduce the independent DOP853 solution of ``tests/reference.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import run_cli as run
from reference import reference_solution

from formation_env.cli import main
from formation_env.core import make_scenario

TRAJ_KEYS = {"t", "q", "p", "e", "dist_err", "lam", "u", "V", "H", "dissipated", "effort"}


@pytest.mark.parametrize("controller", ["ida-pbc", "adaptive", "gradient", "zero"])
def test_simulate_writes_npz(controller, tmp_path, capsys):
    out = tmp_path / "run.npz"
    code, stdout, _ = run(["simulate", "--controller", controller, "--damping", "quadratic",
                           "--t-final", "0.5", "--dt", "1e-3", "--record-dt", "0.1",
                           "--out", str(out), "--no-progress"], capsys)
    assert code == 0
    assert "final max |distance error|" in stdout and "wall time" in stdout
    assert ("energy identity" in stdout) == (controller in ("ida-pbc", "adaptive"))
    with np.load(out) as z:
        keys = set(z.files)
        expected = TRAJ_KEYS | {"config"} | ({"theta"} if controller == "adaptive" else set())
        assert keys == expected
        T, N, E = 6, 4, 6
        assert z["t"].shape == (T,)
        np.testing.assert_allclose(z["t"], np.arange(T) * 0.1, atol=1e-12)
        for k in ("q", "p", "u"):
            assert z[k].shape == (T, N, 3)
        assert z["e"].shape == z["dist_err"].shape == (T, E)
        assert z["lam"].shape == (T, N)
        for k in ("V", "H", "dissipated", "effort"):
            assert z[k].shape == (T,)
        if controller == "adaptive":
            assert z["theta"].shape == (T, N, 3)
            assert np.all(z["theta"][0] == 0.0)
        config = json.loads(str(z["config"]))
    assert config["controller"] == controller and config["damping"] == "quadratic"


def test_simulate_default_damping_is_the_scenarios(tmp_path, capsys):
    out = tmp_path / "run"  # .npz is appended
    code, stdout, _ = run(["simulate", "--t-final", "0.2", "--dt", "1e-3", "--out", str(out)],
                          capsys)
    assert code == 0 and "damping paper" in stdout
    with np.load(tmp_path / "run.npz") as z:
        assert json.loads(str(z["config"]))["damping"] == "paper"
        # planar agents stay exactly in their plane
        assert np.all(z["q"][:, :3, 2] == 0.0)


def test_simulate_random_scenario_with_seed(tmp_path, capsys):
    out = tmp_path / "r.npz"
    code, _, _ = run(["simulate", "--scenario", "random_7", "--seed", "3", "--t-final", "0.2",
                      "--dt", "1e-3", "--record-dt", "0.1", "--out", str(out)], capsys)
    assert code == 0
    with np.load(out) as z:
        assert z["q"].shape == (3, 7, 3)
        np.testing.assert_array_equal(
            z["q"][0], make_scenario("random_7", seed=3).q0)


def test_simulate_default_settings_match_reference(tmp_path, capsys):
    """Default dt and RK4 agree with DOP853 (rtol 1e-11) to 1e-6 m over 10 s."""
    out = tmp_path / "ref.npz"
    code, _, _ = run(["simulate", "--controller", "ida-pbc", "--damping", "quadratic",
                      "--t-final", "10", "--record-dt", "0.1", "--out", str(out)], capsys)
    assert code == 0
    with np.load(out) as z:
        t, q, p = z["t"], z["q"], z["p"]
    scenario = make_scenario("paper_tetrahedron", damping="quadratic")
    q_ref, p_ref, _, _ = reference_solution(scenario, "ida-pbc", t)
    assert np.abs(q - q_ref).max() <= 1e-6
    assert np.abs(p - p_ref).max() <= 1e-5


def test_simulate_diverging_run_exits_1(tmp_path, capsys):
    # the paper's damping is not passive: without cancellation the velocity escapes (~0.5 s)
    out = tmp_path / "div.npz"
    code, _, stderr = run(["simulate", "--controller", "zero", "--damping", "paper",
                           "--t-final", "2", "--dt", "1e-3", "--out", str(out)], capsys)
    assert code == 1
    assert "diverged" in stderr and "non-finite" in stderr
    assert not out.exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenario", "pentagram"], "unknown task 'pentagram'"),
        (["--scenario", "random_x"], "unknown task 'random_x'"),
        (["--dt=-1e-3"], "--dt: must be a finite number > 0, got -1e-3"),
        (["--dt", "-0.001"], "--dt: must be a finite number > 0, got -0.001"),
        (["--dt", "abc"], "--dt: expected a number > 0"),
        (["--t-final", "0"], "--t-final: must be a finite number > 0"),
        (["--dt", "2", "--t-final", "1"], "--dt (2 s) must not exceed --t-final (1 s)"),
        (["--controller", "pd"], "invalid choice: 'pd'"),
        (["--seed", "1"], "--seed applies to random_<N> scenarios only"),
    ],
)
def test_simulate_bad_arguments(args, message, tmp_path, capsys):
    code, _, stderr = run(["simulate", "--out", str(tmp_path / "x.npz"), *args], capsys)
    usage_error(code, stderr, message)
    assert not (tmp_path / "x.npz").exists()


def test_module_entry_point_reports_errors():
    """``python -m formation_env`` is the same command line, with a non-zero exit on errors."""
    res = subprocess.run([sys.executable, "-m", "formation_env", "simulate", "--scenario", "nope"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "unknown task 'nope'" in res.stderr
    res = subprocess.run([sys.executable, "-m", "formation_env", "--help"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    assert "simulate" in res.stdout and "reproduce" in res.stdout


def test_reproduce_short(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    code, stdout, _ = run(["reproduce", "--out-dir", str(tmp_path), "--t-final", "3",
                           "--no-progress"], capsys)
    assert code == 0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == [
        "fig1_trajectories_idapbc.png", "fig2_distance_error_idapbc.png",
        "fig3_momentum_idapbc.png", "fig4_trajectories_adaptive.png",
        "fig5_distance_error_adaptive.png", "fig6_momentum_adaptive.png",
        "fig7_theta_adaptive.png",
    ]
    for name in pngs:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (tmp_path / "summary.md").read_text()
    assert md.strip() in stdout
    assert "| quantity | IDA-PBC, known damping | adaptive IDA-PBC |" in md
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["t_final"] == 3.0 and summary["config"]["damping"] == "paper"
    for key in ("idapbc", "adaptive"):
        r = summary["runs"][key]
        assert r["max_abs_z_planar_m"] == 0.0
        assert r["energy_identity_residual"] < 1e-9
        assert r["target_height_m"] == pytest.approx(5.0 * np.sqrt(2.0 / 3.0))
    assert summary["runs"]["idapbc"]["final_theta"] is None
    theta = np.array(summary["runs"]["adaptive"]["final_theta"])
    assert theta.shape == (4, 3)
    assert np.all(theta[:3, 2] == 0.0)  # a planar agent's z estimate never moves


# --- bad input: one line on stderr naming the argument, exit status 2, before any work ---------


def usage_error(code, err, *names):
    """The one stderr line of a usage error (exit 2, no traceback) that mentions every name."""
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def saved_model(tmp_path_factory):
    """A tiny untrained PPO model saved as baselines/common.save_run does: model.zip + .json."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from formation_env import FormationGymEnv
    from formation_env.saved import save_policy

    opts = {"action_mode": "residual"}
    model = PPO("MlpPolicy", FormationGymEnv("paper_tetrahedron", **opts), n_steps=16,
                batch_size=16, policy_kwargs={"net_arch": [8]}, device="cpu")
    run_dir = tmp_path_factory.mktemp("model")
    save_policy(model, run_dir, task="paper_tetrahedron", options=opts, algo="ppo",
                view="centralized")
    return run_dir


def _model_copy(saved_model, dest, zip_bytes=None, meta=None):
    dest.mkdir()
    (dest / "model.zip").write_bytes(zip_bytes if zip_bytes is not None
                                     else (saved_model / "model.zip").read_bytes())
    (dest / "model.json").write_text(
        meta if isinstance(meta, str) else json.dumps(
            meta if meta is not None else json.loads((saved_model / "model.json").read_text())))
    return dest / "model.zip"


EVAL = ["evaluate", "--seeds", "1", "--t-final", "0.2", "--no-plots", "--no-progress",
        "--trust-pickle"]  # an SB3 model.zip unpickles: the tests' own models are trusted


def evaluate_args(tmp_path, *args):
    return [*EVAL, "--out-dir", str(tmp_path / "ev"), *args]


def test_evaluate_saved_model_fixture_runs(saved_model, tmp_path, capsys):
    code, out, err = run(evaluate_args(tmp_path, "--policies", str(saved_model / "model.zip")),
                         capsys)
    assert code == 0, err
    assert "| ppo |" in out
    assert "--trust-pickle" in out  # the table's command line reruns it as it ran


def test_evaluate_saved_sb3_model_needs_trust(saved_model, tmp_path, capsys):
    """An SB3 model.zip is unpickled when loaded: without --trust-pickle it is refused, in one
    line that says how to opt in, before anything is written."""
    argv = [a for a in evaluate_args(tmp_path, "--policies", str(saved_model)) if a !=
            "--trust-pickle"]
    code, _, err = run(argv, capsys)
    usage_error(code, err, "--policies", "model.zip", "unpickling", "--trust-pickle")
    assert not (tmp_path / "ev").exists()


def _empty_zip() -> bytes:
    import io
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("other", "x")
    return buf.getvalue()


@pytest.mark.parametrize("kind", ["random_bytes", "truncated", "no_data"])
def test_evaluate_corrupt_model_zip(kind, saved_model, tmp_path, capsys):
    good = (saved_model / "model.zip").read_bytes()
    data = {"random_bytes": np.random.default_rng(0).bytes(10), "truncated": good[:len(good) // 2],
            "no_data": _empty_zip()}[kind]
    path = _model_copy(saved_model, tmp_path / "run", zip_bytes=data)
    code, _, err = run(evaluate_args(tmp_path, "--policies", str(path)), capsys)
    usage_error(code, err, "--policies", str(path))
    assert not (tmp_path / "ev").exists()


def _meta(saved_model, **changes):
    meta = json.loads((saved_model / "model.json").read_text())
    for key, value in changes.items():
        if value is KeyError:
            del meta[key]
        else:
            meta[key] = value
    return meta


@pytest.mark.parametrize("meta, names", [
    ({"env_options": {"action_mode": "residual", "dt": "fast"}}, ["env_options.dt", "'fast'"]),
    ({"env_options": {"action_mode": "residual", "u_max": -1.0}}, ["env_options.u_max"]),
    ({"env_options": [1, 2]}, ["'env_options'", "[1, 2]"]),
    ({"interface": KeyError}, ["'interface'", "missing"]),
    ({"interface": "decentralized"}, ["'interface'", "'decentralized'"]),
    ({"normalize": "yes"}, ["'normalize'", "'yes'"]),
    ({"normalize": True}, ["vecnormalize.npz", "vecnormalize.pkl"]),
    ({"sb3_class": "NoSuchAlgo"}, ["'sb3_class'", "'NoSuchAlgo'"]),
    ({"sb3_class": KeyError}, ["missing key 'sb3_class'"]),
    ({"format": KeyError, "format_version": KeyError}, ["format-0 model.json", "save_policy"]),
    ("[1, 2, 3]", ["JSON object", "array"]),
    ("{not json", ["not valid JSON"]),
])
def test_evaluate_bad_model_json(meta, names, saved_model, tmp_path, capsys):
    meta = meta if isinstance(meta, str) else _meta(saved_model, **meta)
    path = _model_copy(saved_model, tmp_path / "run", meta=meta)
    code, _, err = run(evaluate_args(tmp_path, "--policies", str(path)), capsys)
    line = usage_error(code, err, "--policies", *names)
    assert "model.json" in line or "model.zip" in line
    assert not (tmp_path / "ev").exists()


def test_evaluate_model_of_another_formation(saved_model, tmp_path, capsys):
    code, _, err = run(evaluate_args(tmp_path, "--scenario", "random_5", "--policies",
                                     str(saved_model / "model.zip")), capsys)
    usage_error(code, err, "--policies", "shapes")


@pytest.mark.parametrize("item, key", [
    ("dt=abc", "dt"),
    ("max_steps=null", "max_steps"),
    ("u_max=Infinity", "u_max"),
    ("u_sat=-Infinity", "u_sat"),
    ("obs_noise=NaN", "obs_noise"),
    ("mass_range=[1,NaN]", "mass_range"),
    ("scenario=tetrahedron", "scenario"),
    ("no_such_option=1", "no_such_option"),
    ("=1", "KEY=VALUE"),
])
def test_evaluate_bad_env_option(item, key, tmp_path, capsys):
    code, _, err = run(evaluate_args(tmp_path, "--policies", "zero", "--set", item), capsys)
    usage_error(code, err, "--set", key)
    assert not (tmp_path / "ev").exists()


@pytest.mark.parametrize("args, names", [
    (["--seed-start", "-5"], ["--seed-start", ">= 0", "-5"]),
    (["--seeds", "0"], ["--seeds", ">= 1"]),
    (["--scenario", "nope"], ["--scenario", "'nope'"]),
    (["--t-final", "0.01"], ["--t-final", "dt"]),
    (["--set", "dt=1e-6", "--t-final", "1e4"], ["--t-final", "1e+08"]),
    (["--policies", "policy:adaptive@fast"], ["--policies", "'fast'"]),
    (["--policies", "zero", "adaptive", "--labels", "a"], ["--labels"]),
])
def test_evaluate_bad_arguments(args, names, tmp_path, capsys):
    argv = evaluate_args(tmp_path, *args)
    if "--policies" not in args:
        argv += ["--policies", "zero"]
    code, _, err = run(argv, capsys)
    usage_error(code, err, *names)
    assert not (tmp_path / "ev").exists()


def test_simulate_empty_out(capsys):
    code, _, err = run(["simulate", "--out", "", "--t-final", "0.1"], capsys)
    usage_error(code, err, "--out", "''")


def test_simulate_out_directory(tmp_path, capsys):
    """An existing directory as --out is named (it used to write DIR.npz beside it)."""
    code, _, err = run(["simulate", "--out", str(tmp_path), "--t-final", "0.1"], capsys)
    usage_error(code, err, "--out", "is a directory", str(tmp_path / "run.npz"))
    assert list(tmp_path.parent.glob(tmp_path.name + ".npz")) == []


def test_simulate_too_many_steps(tmp_path, capsys):
    code, _, err = run(["simulate", "--dt", "1e-300", "--t-final", "0.1",
                        "--out", str(tmp_path / "x.npz")], capsys)
    usage_error(code, err, "--dt", "1e+08", "1e-300")
    code, _, err = run(["simulate", "--dt", "1e-3", "--t-final", "1e5", "--record-dt", "1e-3",
                        "--out", str(tmp_path / "x.npz")], capsys)
    usage_error(code, err, "--record-dt")
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("args, flag", [
    (["--seed", "-1", "--scenario", "random_5"], "--seed"),
    (["--theta0", "nan", "--controller", "adaptive"], "--theta0"),
])
def test_simulate_bad_numbers(args, flag, tmp_path, capsys):
    code, _, err = run(["simulate", "--t-final", "0.1", "--out", str(tmp_path / "x.npz"), *args],
                       capsys)
    usage_error(code, err, flag)


def test_benchmark_repeats_must_be_positive(capsys):
    code, _, err = run(["benchmark", "--repeats", "0", "--quick", "--no-peers"], capsys)
    usage_error(code, err, "--repeats", "in [1, 100]", "0")
    code, _, err = run(["benchmark", "--repeats", "101", "--quick", "--no-peers"], capsys)
    usage_error(code, err, "--repeats", "in [1, 100]", "101")


def test_benchmark_reports_the_batched_env_per_core(monkeypatch):
    """From STEP_PARALLEL_MIN_BATCH formations the batched env also runs on one thread, beside
    VMAS's one thread; FORMATION_ENV_THREADS is restored afterwards."""
    from formation_env import compiled
    from formation_env.lab import benchmark

    monkeypatch.setenv(compiled.THREADS_VAR, "2")
    seen = []
    real = benchmark.vec_env_step

    def spy(b, **kw):
        seen.append((b, compiled.n_threads()))
        return real(b, **kw)

    monkeypatch.setattr(benchmark, "vec_env_step", spy)
    b = compiled.STEP_PARALLEL_MIN_BATCH
    res = benchmark.run_all(batch_sizes=(4, b - 1, b), scaling_ns=(4,), repeats=1, quick=True,
                            peers=False)
    assert seen == [(4, 2), (b - 1, 2), (b, 2), (b, 1)]
    assert compiled.n_threads() == 2
    assert [("ours_1thread" in row) for row in res["batched"]] == [False, False, True]
    assert "formation_env, 1 thread" not in benchmark.format_tables(res)  # no VMAS: no ratio
    res["batched"][2]["vmas"] = {"steps_per_s": 1000.0}
    one = res["batched"][2]["ours_1thread"]["steps_per_s"]
    table = benchmark.format_tables(res)
    assert f"| {b} | {one:,.0f} | 1,000 | {one / 1000:.2f}x |" in table
    assert f"threads from {b} formations; VMAS runs on one" in table


def test_benchmark_rollouts_time_the_same_count_on_both_sides(monkeypatch):
    """A timed repeat of a small batch runs several rollouts (max(1, 64 // B)), and the peer's
    lax.scan is asked for the same number of rollouts of the same length."""
    import types

    from formation_env.lab import benchmark

    assert [benchmark.rollouts_per_repeat(b) for b in (1, 2, 32, 64, 1024)] == [64, 32, 2, 1, 1]
    calls = []
    from formation_env import evaluation

    real = evaluation.rollout
    monkeypatch.setattr(evaluation, "rollout", lambda *a, **k: calls.append(a[3]) or real(*a, **k))
    r = benchmark.rollout_steps(2, t_final=0.1, repeats=2)
    assert r["settings"]["rollouts_per_repeat"] == 32
    assert len(calls) == 32 * 3  # warm-up and two repeats
    with pytest.raises(ValueError, match="calls must be >= 1, got 0"):
        benchmark.rollout_steps(2, t_final=0.1, calls=0)
    asked = []

    def jaxmarl(**kw):
        asked.append(kw)
        return {"steps_per_s": 1.0}

    fake = types.SimpleNamespace(jaxmarl_simple_spread=jaxmarl, mpe2_simple_spread_parallel=None,
                                 vmas_navigation=None)
    import formation_env.lab

    monkeypatch.setitem(sys.modules, "formation_env.lab.peers", fake)
    monkeypatch.setattr(formation_env.lab, "peers", fake, raising=False)
    monkeypatch.setattr(benchmark, "parallel_env_step", lambda **k: {"steps_per_s": 1.0})
    monkeypatch.setattr(benchmark, "_peer", lambda fn, *a, **k: (fn(*a, **k), None)
                        if fn is jaxmarl and k.get("scan_length") else (None, "skipped"))
    monkeypatch.setattr(benchmark, "scaling", lambda *a, **k: [])
    res = benchmark.run_all(batch_sizes=(2,), repeats=1, quick=True)
    steps = res["rollouts"][0]["ours"]["settings"]["steps"]
    assert asked == [{"num_envs": 2, "n_steps": 32 * steps, "repeats": 1, "mode": "scan",
                      "scan_length": steps}]


@pytest.fixture
def not_a_dir(tmp_path):
    """A regular file: nothing can be created under it."""
    f = tmp_path / "file"
    f.write_text("")
    return f


@pytest.mark.parametrize("argv, flag", [
    (["simulate", "--t-final", "0.1", "--out", "{bad}/run.npz"], "--out"),
    (["reproduce", "--t-final", "0.1", "--out-dir", "{bad}/figs"], "--out-dir"),
    ([*EVAL, "--policies", "zero", "--out-dir", "{bad}/ev"], "--out-dir"),
    ([*EVAL, "--policies", "zero", "--out-dir", "{tmp}/ev", "--markdown", "{bad}/r.md"],
     "--markdown"),
    ([*EVAL, "--policies", "zero", "--out-dir", "{file}"], "--out-dir"),
    ([*EVAL, "--policies", "zero", "--out-dir", "{tmp}/ev", "--markdown", "{tmp}"],
     "--markdown"),
    (["benchmark", "--quick", "--no-peers", "--json", "{bad}/b.json"], "--json"),
])
def test_unwritable_output_is_rejected_up_front(argv, flag, not_a_dir, tmp_path, capsys):
    argv = [a.format(bad=not_a_dir / "sub", file=not_a_dir, tmp=tmp_path) for a in argv]
    code, _, err = run(argv, capsys)
    names = [flag] + ([str(not_a_dir)] if any(str(not_a_dir) in a for a in argv) else [])
    usage_error(code, err, *names)
    assert not (tmp_path / "ev").exists()


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes into read-only directories")
def test_read_only_out_dir(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        code, _, err = run([*EVAL, "--policies", "zero", "--out-dir", str(ro / "ev")], capsys)
        usage_error(code, err, "--out-dir", "not writable")
    finally:
        ro.chmod(0o700)


def test_user_errors_raised_while_checking_are_one_line(monkeypatch, tmp_path, capsys):
    import formation_env.cli as cli

    def check(args):
        raise PermissionError(13, "Permission denied", "/some/input")

    monkeypatch.setattr(cli, "_check_simulate", check)
    code, _, err = run(["simulate", "--out", str(tmp_path / "x.npz")], capsys)
    usage_error(code, err, "Permission denied", "/some/input")


def test_bugs_are_not_swallowed(monkeypatch, tmp_path):
    import formation_env.cli as cli

    def check(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli, "_check_simulate", check)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["simulate", "--out", str(tmp_path / "x.npz")])


def test_benchmark_scaling_interleaves_the_sizes(monkeypatch):
    """Every env is built before the first timed step; each round makes SCALING_SLICES passes
    over the sizes, each with its share of the round's steps, in an order that alternates from
    pass to pass, and sums them; the ratios are reported of the medians and round by round."""
    from formation_env.lab import benchmark

    order, walls = [], []
    real = benchmark._scaling_run

    def spy(env, zero, k, clock):
        out = real(env, zero, k, clock)
        order.append((env.task.n_agents, k))
        walls.append(out[0])
        return out

    monkeypatch.setattr(benchmark, "_scaling_run", spy)
    sc = benchmark.scaling((3, 5), repeats=3, quick=True)
    slices = benchmark.SCALING_SLICES
    assert order[:2] == [(5, 10), (3, 10)]  # the warm-up round
    timed = order[2:]
    assert len(timed) == 3 * slices * 2
    sizes = [n for n, _ in timed]
    assert sizes == [3, 5, 5, 3] * (3 * slices // 2) + [3, 5] * (3 * slices % 2)
    steps = {3: 666, 5: 400}  # max(5, 2000 // N)
    for n, per in steps.items():  # each round: every step of the size, over the passes
        ks = [k for m, k in timed if m == n]
        assert [sum(ks[i * slices:(i + 1) * slices]) for i in range(3)] == [per] * 3
    assert [r["n_agents"] for r in sc] == [3, 5]
    for j, r in enumerate(sc):
        assert len(r["round_s_per_call"]) == 3
        assert r["median_s_per_call"] == sorted(r["round_s_per_call"])[1]
        mine = [w for (n, _), w in zip(timed, walls[2:], strict=True) if n == (3, 5)[j]]
        for i in range(3):
            assert r["round_s_per_call"][i] == pytest.approx(
                sum(mine[i * slices:(i + 1) * slices]) / steps[(3, 5)[j]], rel=1e-12)
    ratio = benchmark.scaling_ratio(sc, 3, 5)
    rounds = [b / a for a, b in zip(sc[0]["round_s_per_call"], sc[1]["round_s_per_call"],
                                    strict=True)]
    assert ratio == {"of_medians": sc[1]["median_s_per_call"] / sc[0]["median_s_per_call"],
                     "round_median": sorted(rounds)[1], "round_min": min(rounds),
                     "round_max": max(rounds)}
    assert benchmark.scaling_ratio(sc, 3, 7) is None
    with pytest.raises(ValueError, match="repeats must be >= 1, got 0"):
        benchmark.scaling((3,), repeats=0)


def test_benchmark_single_env_alternates_with_mpe2(monkeypatch):
    """The single-env rows: ours and MPE2 one timed repeat each, alternating, each reported by
    its median round, and the ratio round by round."""
    import types

    import formation_env.lab
    from formation_env.lab import benchmark

    calls = []
    rates = iter([30.0, 2.0, 10.0, 4.0, 20.0, 1.0])

    def ours(**kw):
        calls.append(("ours", kw["repeats"]))
        r = next(rates)
        return {"steps_per_s": r, "cpu_steps_per_s": r}

    def mpe(**kw):
        calls.append(("mpe2", kw["repeats"]))
        r = next(rates)
        return {"steps_per_s": r, "cpu_steps_per_s": r}

    fake = types.SimpleNamespace(mpe2_simple_spread_parallel=mpe, vmas_navigation=None,
                                 jaxmarl_simple_spread=None)
    monkeypatch.setitem(sys.modules, "formation_env.lab.peers", fake)
    monkeypatch.setattr(formation_env.lab, "peers", fake, raising=False)
    monkeypatch.setattr(benchmark, "parallel_env_step", ours)
    monkeypatch.setattr(benchmark, "_peer", lambda fn, *a, **k: (fn(*a, **k), None)
                        if fn is mpe else (None, "skipped"))
    monkeypatch.setattr(benchmark, "scaling", lambda *a, **k: [])
    res = benchmark.run_all(batch_sizes=(), repeats=3, quick=True)
    assert calls == [("ours", 1), ("mpe2", 1)] * 3
    assert res["single"]["ours"]["steps_per_s"] == 20.0  # the median of 30, 10, 20
    assert res["single"]["ours"]["round_steps_per_s"] == [30.0, 10.0, 20.0]
    assert res["single"]["mpe2"]["steps_per_s"] == 2.0  # of 2, 4, 1
    assert res["single"]["ours"]["repeats"] == res["single"]["mpe2"]["repeats"] == 3
    text = benchmark.format_tables(res)
    assert "formation_env / MPE2: 10.0x (wall), 10.0x (CPU); round by round (the two " \
           "alternating): median 15.0x, 2.5x to 20.0x" in text
    assert benchmark.median_round([{"steps_per_s": 2.0}, {"steps_per_s": 1.0}])["steps_per_s"] \
        == 1.0  # the lower middle of an even count
    with pytest.raises(ValueError, match="at least one round"):
        benchmark.median_round([])


def test_benchmark_reports_cpu_steal(tmp_path):
    """The machine line carries the share of CPU time a virtual machine's host took away
    (/proc/stat's steal column), which explains a run slower than its neighbours."""
    from formation_env.lab import benchmark

    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 800 10 0 5 35 0 0\ncpu0 1 2 3 4 5 6 7 8 9 10\n")
    assert benchmark.cpu_ticks(str(stat)) == (35, 1000)
    assert benchmark.steal_percent((35, 1000), (85, 2000)) == 5.0
    assert benchmark.steal_percent(None, (85, 2000)) is None
    assert benchmark.steal_percent((35, 1000), (35, 1000)) is None
    assert benchmark.cpu_ticks(str(tmp_path / "missing")) is None
    stat.write_text("intr 1 2 3\n")
    assert benchmark.cpu_ticks(str(stat)) is None


def test_benchmark_batched_rows_alternate_with_vmas(monkeypatch):
    """Each batched row: ours (threaded, then one thread from STEP_PARALLEL_MIN_BATCH) and VMAS one
    timed repeat each per round, each reported by its median round, the ratio round by round."""
    import types

    import formation_env.lab
    from formation_env import compiled
    from formation_env.lab import benchmark

    monkeypatch.setenv(compiled.THREADS_VAR, "2")
    calls = []
    rates = iter([8.0, 4.0, 2.0, 6.0, 3.0, 4.0, 10.0, 5.0, 1.0])

    def ours(b, **kw):
        calls.append(("ours", compiled.n_threads(), kw["repeats"]))
        return {"steps_per_s": next(rates)}

    def vmas(**kw):
        calls.append(("vmas", kw["repeats"]))
        return {"steps_per_s": next(rates)}

    fake = types.SimpleNamespace(mpe2_simple_spread_parallel=None, vmas_navigation=vmas,
                                 jaxmarl_simple_spread=None)
    monkeypatch.setitem(sys.modules, "formation_env.lab.peers", fake)
    monkeypatch.setattr(formation_env.lab, "peers", fake, raising=False)
    monkeypatch.setattr(benchmark, "vec_env_step", ours)
    monkeypatch.setattr(benchmark, "parallel_env_step",
                        lambda **k: {"steps_per_s": 1.0, "cpu_steps_per_s": 1.0})
    monkeypatch.setattr(benchmark, "_peer", lambda fn, *a, **k: (fn(*a, **k), None)
                        if fn is vmas else (None, "skipped"))
    monkeypatch.setattr(benchmark, "rollout_steps", lambda *a, **k: {
        "steps_per_s": 1.0, "settings": {"steps": 20, "rollouts_per_repeat": 1}})
    monkeypatch.setattr(benchmark, "scaling", lambda *a, **k: [])
    b = compiled.STEP_PARALLEL_MIN_BATCH
    res = benchmark.run_all(batch_sizes=(b,), repeats=3, quick=True)
    assert calls == [("ours", 2, 1), ("ours", 1, 1), ("vmas", 1)] * 3
    row = res["batched"][0]
    assert row["ours"]["round_steps_per_s"] == [8.0, 6.0, 10.0]
    assert row["ours"]["steps_per_s"] == 8.0 and row["ours_1thread"]["steps_per_s"] == 4.0
    assert row["vmas"]["steps_per_s"] == 2.0 and row["vmas"]["repeats"] == 3
    assert f"ours / VMAS round by round (the two alternating): B = {b}: median 4.00x, 1.50x " \
           "to 10.00x" in benchmark.format_tables(res)
