"""Tests of the ``formation-env`` command line: ``simulate`` and ``reproduce``.

Plumbing tests use short horizons and coarse steps; one test checks that the default settings
reproduce the independent DOP853 solution of ``tests/reference.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from reference import reference_solution

from formation_env.cli import main
from formation_env.core import make_scenario

TRAJ_KEYS = {"t", "q", "p", "e", "dist_err", "lam", "u", "V", "H", "dissipated", "effort"}


def run(argv, capsys):
    """``main(argv)`` -> (exit code, stdout, stderr); argparse errors give their SystemExit code."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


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
        (["--scenario", "pentagram"], "unknown scenario 'pentagram'"),
        (["--scenario", "random_x"], "unknown scenario 'random_x'"),
        (["--dt=-1e-3"], "--dt: must be a finite number > 0, got -1e-3"),
        (["--dt", "-0.001"], "--dt: must be a finite number > 0, got -0.001"),
        (["--dt", "abc"], "--dt: expected a number > 0"),
        (["--t-final", "0"], "--t-final: must be a finite number > 0"),
        (["--dt", "2", "--t-final", "1"], "--dt (2 s) must not exceed --t-final (1 s)"),
        (["--controller", "pid"], "invalid choice: 'pid'"),
        (["--seed", "1"], "--seed applies to random_<N> scenarios only"),
    ],
)
def test_simulate_bad_arguments(args, message, tmp_path, capsys):
    code, _, stderr = run(["simulate", "--out", str(tmp_path / "x.npz"), *args], capsys)
    assert code == 2
    assert message in stderr
    assert not (tmp_path / "x.npz").exists()


def test_module_entry_point_reports_errors():
    """``python -m formation_env`` is the same command line, with a non-zero exit on errors."""
    res = subprocess.run([sys.executable, "-m", "formation_env", "simulate", "--scenario", "nope"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "unknown scenario 'nope'" in res.stderr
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
