"""formation-env sweep: every policy at every value of one axis, same seeds, CSV and plots."""

from __future__ import annotations

import csv

import pytest

from formation_env import cli
from formation_env.evaluation import EvalInputError
from formation_env.sweep import AXES, axis_options, plan_sweep, sweep


def test_axis_rules():
    assert axis_options("control_rate", 20) == {"dt": 0.05, "substeps": 5}
    assert axis_options("control_rate", 200) == {"dt": 0.005, "substeps": 1}
    assert axis_options("obs_delay", 2) == {"obs_delay": 2}
    assert axis_options("mass_scale", 1.2) == {"mass_range": (1.2, 1.2)}
    with pytest.raises(ValueError, match="integer"):
        axis_options("obs_delay", 1.5)
    with pytest.raises(ValueError, match="axis must be one of"):
        axis_options("wind", 1.0)
    assert set(AXES) == {"control_rate", "obs_delay", "act_delay", "obs_noise", "dropout",
                         "actuator_tau", "u_sat", "mass_scale"}


def test_every_value_runs_for_the_same_time():
    plan = plan_sweep("triangle", "control_rate", [10, 40], ["zero"], n_seeds=1)
    assert [p.t_final for p in plan.plans] == [30.0, 30.0]


def test_sweep_rows_label_the_privileged_controllers():
    res = sweep("triangle", "obs_noise", [0.0, 0.05], ["adaptive", "sampled:adaptive", "zero"],
                n_seeds=3, t_final=2.0)
    assert len(res.rows) == 6
    by = {(r["spec"], r["value"]): r for r in res.rows}
    assert by["adaptive", 0.0]["privileged"] and not by["sampled:adaptive", 0.0]["privileged"]
    # the privileged controller does not see the noise; the sampled one does
    assert by["adaptive", 0.0]["final_max"] == by["adaptive", 0.05]["final_max"]
    assert by["sampled:adaptive", 0.0]["final_max"] != by["sampled:adaptive", 0.05]["final_max"]
    for r in res.rows:
        assert 0.0 <= r["success_lo"] <= r["success"] <= r["success_hi"] <= 1.0


def test_cli_writes_csv_and_plots(tmp_path, capsys):
    out = tmp_path / "sw"
    code = cli.main(["sweep", "--task", "triangle", "--axis", "dropout", "--values", "0", "0.3",
                     "--policies", "sampled:gradient", "gradient", "--seeds", "2", "--t-final",
                     "1", "--out-dir", str(out), "--no-progress"])
    assert code == 0
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert len(rows) == 4 and {r["value"] for r in rows} == {"0.0", "0.3"}
    assert sorted(p.name for p in out.glob("*.png")) == [
        "sweep_dropout_energy.png", "sweep_dropout_final_max.png", "sweep_dropout_settling.png",
        "sweep_dropout_success.png"]
    assert "wrote 5 files" in capsys.readouterr().out


@pytest.mark.parametrize("args, name", [
    (["--axis", "wind", "--values", "1"], "--axis"),
    (["--axis", "obs_delay", "--values", "0.5"], "--values"),
    (["--axis", "dropout", "--values", "1.0"], "dropout"),
    (["--axis", "dropout", "--values", "0.1", "--policies", "sampled:nope"], "--policies"),
    (["--axis", "dropout", "--values", "nan"], "--values"),
])
def test_cli_bad_arguments_are_one_line(args, name, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", "--task", "triangle", "--seeds", "1", "--out-dir", str(tmp_path),
                  *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and name in err[0] and "Traceback" not in err[0]


def test_plan_names_the_bad_argument():
    with pytest.raises(EvalInputError) as exc:
        plan_sweep("triangle", "u_sat", [], ["zero"])
    assert exc.value.argument == "values"
