"""Every output labels the rows that use the true state: the analytic controllers by their plain
names, a saved residual model whose base reads the true state, a model distilled from a
privileged teacher; ``results.csv`` says what each row acts on, ``sweep.csv`` flags them, and
the docs' learned-policy GIF only takes MLP runs (nothing unpickled) and says so too."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli as run

from formation_env.evaluation import INFORMATION, PRIVILEGED, PRIVILEGED_TEACHER, evaluate

ROOT = Path(__file__).resolve().parents[1]
EVAL = ["--seeds", "2", "--t-final", "1", "--no-plots", "--no-progress"]


def mlp_run(path: Path, options: dict | None = None, extra: dict | None = None,
            task: str = "tetrahedron") -> Path:
    """A saved (untrained) grouped MLP policy of ``task`` with env ``options``: its run
    directory."""
    from formation_env.envs.task import EnvConfig, FormationTask
    from formation_env.saved import mlp_shapes, save_mlp_policy

    options = dict(options or {})
    t = FormationTask(EnvConfig.make(task, **options))
    rng = np.random.default_rng(0)
    nets = {}
    for name, ((d,), (k,)) in mlp_shapes("grouped", t).items():
        nets[name] = [(rng.normal(0, 0.1, (d, 8)).astype(np.float32), np.zeros(8, np.float32)),
                      (rng.normal(0, 0.1, (8, k)).astype(np.float32), np.zeros(k, np.float32))]
    save_mlp_policy(nets, path, task=task, options=options, algo="ppo", view="grouped",
                    extra=extra)
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Saved MLP runs: on a privileged base, on a measured base, in force mode, and a
    force-mode student of a privileged teacher (as baselines/dagger.py records it)."""
    root = tmp_path_factory.mktemp("runs")
    return {
        "base": mlp_run(root / "base", {"action_mode": "residual"}),
        "measured": mlp_run(root / "measured", {"action_mode": "residual",
                                                "reference_input": "measured"}),
        "force": mlp_run(root / "force"),
        "student": mlp_run(root / "student", extra={"teacher": "adaptive",
                                                    "privileged_teacher": True}),
    }


def test_results_csv_says_what_each_row_acts_on(runs, tmp_path):
    """``results.csv`` had no information column: a privileged row read like any other."""
    specs = ["zero", "adaptive", "sampled:adaptive", "policy:gradient", str(runs["base"]),
             str(runs["measured"]), str(runs["force"]), str(runs["student"])]
    res = evaluate(specs, "tetrahedron", n_seeds=2, t_final=1.0)
    res.write(tmp_path, plots=False)
    with open(tmp_path / "results.csv") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    assert reader.fieldnames[-1] == "information"
    assert reader.fieldnames[:4] == ["policy", "spec", "integrator", "n"]  # kept, in order
    got = [r["information"] for r in rows]
    assert got == ["none", "privileged", "agents", "agents", "privileged", "agents", "agents",
                   "privileged"]
    assert set(got) <= set(INFORMATION)
    assert [r["information"] for r in res.rows()] == got


def test_saved_models_on_true_state_are_noted_privileged(runs):
    res = evaluate([str(runs["base"]), str(runs["measured"]), str(runs["student"])],
                   "tetrahedron", n_seeds=2, t_final=1.0)
    notes = {r.spec: r.note for r in res.runners}
    assert notes[str(runs["base"])] == PRIVILEGED
    assert notes[str(runs["measured"])] == ""
    assert notes[str(runs["student"])] == PRIVILEGED_TEACHER
    md = res.markdown()
    assert f"`{runs['base']}` ({PRIVILEGED})" in md
    assert f"`{runs['student']}` ({PRIVILEGED_TEACHER})" in md
    assert PRIVILEGED_TEACHER.startswith("privileged:")


def test_a_privileged_note_keeps_the_physics_note(runs):
    """A model on a privileged base evaluated on other physics: both notes."""
    res = evaluate([str(runs["base"])], "tetrahedron", n_seeds=2, t_final=1.0,
                   options={"u_sat": 80.0})
    assert res.runners[0].note.startswith(PRIVILEGED + "; trained with different")


def test_sweep_flags_saved_privileged_models(runs, tmp_path, capsys):
    """sweep.py wrote privileged=False for every saved model."""
    code, _, err = run(["sweep", "--task", "tetrahedron", "--axis", "u_sat", "--values", "80",
                        "--policies", "adaptive", "sampled:adaptive", str(runs["base"]),
                        str(runs["student"]), str(runs["force"]), *EVAL,
                        "--out-dir", str(tmp_path)], capsys)
    assert code == 0, err
    with open(tmp_path / "sweep.csv") as fh:
        flags = [r["privileged"] for r in csv.DictReader(fh)]
    assert flags == ["True", "False", "True", "True", "False"]


# -- the docs' learned-policy GIF ---------------------------------------------------------------
sys.path.insert(0, str(ROOT / "docs" / "_scripts"))
import gen_tasks  # noqa: E402


def _sb3_shaped(run_dir: Path, marker: Path) -> None:
    """Make ``run_dir`` look like a newer SB3 shared run whose model.zip would run code when
    unpickled (it touches ``marker``)."""
    import base64
    import pickle
    import zipfile

    class Touch:
        def __reduce__(self):
            return (Path.touch, (marker,))

    meta = json.loads((run_dir / "model.json").read_text())
    meta.update(backend="sb3", view="shared", sb3_class="PPO", observation_shape=[4],
                action_shape=[3], normalize=False)
    meta.pop("networks")
    (run_dir / "model.json").write_text(json.dumps(meta))
    blob = base64.b64encode(pickle.dumps(Touch())).decode()
    with zipfile.ZipFile(run_dir / "model.zip", "w") as z:
        z.writestr("data", json.dumps({"policy_class": {":serialized:": blob}}))


def test_docs_gif_takes_only_mlp_runs(tmp_path):
    import os
    import time

    mlp = mlp_run(tmp_path / "runs" / "a", {"action_mode": "residual"})
    sb3 = mlp_run(tmp_path / "runs" / "b")
    marker = tmp_path / "ran"
    _sb3_shaped(sb3, marker)
    later = time.time() + 10
    os.utime(sb3 / "model.json", (later, later))  # the newest run
    found = gen_tasks.trained_runs(tmp_path / "runs")
    assert list(found) == ["tetrahedron"]
    assert found["tetrahedron"].backend == "mlp"
    assert found["tetrahedron"].meta_path == mlp / "model.json"
    assert not marker.exists()


def test_docs_gif_labels_privileged_runs_and_names_the_reason(runs, tmp_path):
    pytest.importorskip("imageio", reason="GIFs need imageio (extra 'plot')")
    from formation_env.saved import load_policy

    base, student, force = (load_policy(runs[k]) for k in ("base", "student", "force"))
    assert "privileged" in gen_tasks.learned_note(base)
    assert "privileged" in gen_tasks.learned_note(student)
    assert "privileged" not in gen_tasks.learned_note(force)
    note = gen_tasks.render_gif("tetrahedron", tmp_path / "x.gif", base, seed=10_000)
    reason = note.rsplit("(", 1)[1].rstrip(")")
    assert reason in ("collision", "non_finite", "time_limit"), note
    page = gen_tasks.task_page("tetrahedron", ROOT / "docs", gen_tasks.env_sections(), "n",
                               ("runs/x", note, gen_tasks.learned_note(base)))
    assert "**privileged**" in page


def test_the_label_follows_the_env_the_policy_runs_in():
    """A residual ``module:function`` policy is privileged exactly when the env it runs in puts
    its base on the true state: on ``tetrahedron`` (default input "true") it is; on
    ``digital_tetrahedron``, whose own default is ``reference_input="measured"``, it is not,
    though its options do not say so."""
    spec = "callable_policy_fixture:zero_residual"
    on_true = evaluate([spec], "tetrahedron", n_seeds=1, t_final=0.5)
    on_measured = evaluate([spec], "digital_tetrahedron", n_seeds=1, t_final=0.5)
    assert [r["information"] for r in on_true.rows()] == ["privileged"]
    assert on_true.runners[0].note.startswith(PRIVILEGED)
    assert [r["information"] for r in on_measured.rows()] == ["agents"]
    assert PRIVILEGED not in on_measured.runners[0].note
