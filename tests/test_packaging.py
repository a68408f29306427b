"""What a plain ``pip install formation-env`` (no extras) gets: numba, a benchmark that runs
without SB3/torch, peers found inside the package, one-line messages naming a missing extra."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")


def _project() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as fh:
        return tomllib.load(fh)["project"]


def test_numba_is_a_core_dependency():
    deps = [d.replace(" ", "") for d in _project()["dependencies"]]
    assert any(d.startswith("numba>=") for d in deps), deps
    extras = _project()["optional-dependencies"]
    # extras that other extras refer to exist ("formation-env[a,b]")
    for name, reqs in extras.items():
        for r in reqs:
            if r.startswith("formation-env["):
                for ref in r[len("formation-env["):-1].split(","):
                    assert ref in extras, f"extra {name!r} refers to missing extra {ref!r}"


# Runs in a fresh interpreter with the optional pieces made unimportable.
_CHILD = r"""
import contextlib, io, json, runpy, sys

BLOCKED = ("stable_baselines3", "torch", "matplotlib", "tensorboard", "supersuit",
           "vmas", "mpe2", "jax", "jaxmarl")

class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}")

sys.meta_path.insert(0, Block())

from formation_env.lab import benchmark, peers
from formation_env.cli import main

out = {}
res = benchmark.run_all(batch_sizes=(1, 4), scaling_ns=(4,), repeats=1, quick=True, peers=True)
table = benchmark.format_tables(res)
out["table_ok"] = "| 4 |" in table and "formation_env ParallelEnv" in table
out["batched"] = [r["ours"]["steps_per_s"] > 0 for r in res["batched"]]
out["notes"] = res["notes"]
try:
    peers.vmas_navigation(num_envs=1, n_steps=2, repeats=1)
except ImportError as exc:
    out["vmas_error"] = str(exc)

err = io.StringIO()
with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
    out["reproduce_code"] = main(["reproduce", "--out-dir", sys.argv[1]])
out["reproduce_err"] = err.getvalue()

script = runpy.run_path(sys.argv[2], run_name="not_main")  # benchmarks/peers.py, thin
out["script_reexports"] = script["run_all"] is peers.run_all
out["loaded"] = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps(out))
"""


def test_benchmark_and_peers_need_no_optional_extras(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(tmp_path / "rep"), str(ROOT / "benchmarks" / "peers.py")],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["loaded"] == []
    assert out["table_ok"] and out["batched"] == [True, True]
    # every peer skipped with a note naming the extra
    assert len(out["notes"]) == 3 and all("formation-env[peers]" in n for n in out["notes"])
    assert "formation-env[peers]" in out["vmas_error"]
    # reproduce without matplotlib: exit 1, one line naming the extra, nothing written
    assert out["reproduce_code"] == 1
    assert out["reproduce_err"].strip().splitlines() == [
        "formation-env reproduce: plotting needs matplotlib: pip install 'formation-env[plot]'"]
    assert not (tmp_path / "rep").exists()
    assert out["script_reexports"]


def test_benchmark_does_not_load_files_by_path():
    src = (ROOT / "formation_env" / "lab" / "benchmark.py").read_text()
    assert "spec_from_file_location" not in src and "benchmarks/peers.py" not in src
