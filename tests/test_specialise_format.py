"""The specialised kernels do not depend on how the package's source is formatted:
``ruff format`` of a copy of the whole package generates the same specialised modules (the same
syntax trees, so numba compiles the same code) with the fast path on, no warning."""

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUFF = Path(sys.executable).with_name("ruff")

# every function and assignment of the generated modules of a few structures (observed and
# not, noisy and not, frames, lag, saturation, rk5, an exponent of 3, a large formation), as
# syntax trees; the fast path's choice for a large batch
GENERATE = """
import ast, dataclasses, json, warnings
warnings.simplefilter("error")
from formation_env import compiled
from formation_env.compiled import specialise
from formation_env.core.presets import make_scenario
from formation_env.envs.task import EnvConfig, FormationTask
oct3 = make_scenario("octahedron")
oct3 = dataclasses.replace(oct3, formation=dataclasses.replace(oct3.formation, ell=3))
cases = [("paper_tetrahedron", {}), ("tetrahedron", {"u_sat": 50.0, "obs_noise": 0.01}),
         ("square", {"frame": "local", "actuator_tau": 0.2}),
         ("triangle", {"method": "rk5", "substeps": 2}), (oct3, {"reference": "ida-pbc"}),
         ("random_12", {})]
out = {}
for i, (sc, opt) in enumerate(cases):
    call = FormationTask(EnvConfig.make(sc, action_mode="residual", **opt)).period.kernel
    st = specialise.structure(call.plan, noiseless=call.noiseless)
    tree = ast.parse(specialise.module_source(st))
    out[str(i)] = [ast.dump(node) for node in tree.body[1:]]  # (the docstring names the structure)
    # the module is written and imported (numba compiles at the first call, not here)
    fast = call.kernels_for(specialise.MIN_BATCH)[0] is not compiled.control_period
    out[str(i) + "_fast"] = fast or len(st.planar) > compiled.LANES_MAX_AGENTS
print(json.dumps(out))
"""


def _generate(tree: Path, cache: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1",
           "FORMATION_ENV_CACHE": str(cache), "FORMATION_ENV_SPECIALISE": "1"}
    proc = subprocess.run([sys.executable, "-c", GENERATE], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not RUFF.exists() and shutil.which("ruff") is None,
                    reason="ruff is not installed")
def test_ruff_format_of_the_package_keeps_the_specialised_kernels(tmp_path):
    ruff = str(RUFF) if RUFF.exists() else shutil.which("ruff")
    copy = tmp_path / "formatted"
    shutil.copytree(ROOT / "formation_env", copy / "formation_env",
                    ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([ruff, "format", "--no-cache", "--isolated", "--line-length", "88",
                    str(copy / "formation_env")], check=True, capture_output=True)
    kernel = (copy / "formation_env" / "compiled" / "lanes.py").read_text()
    assert kernel != (ROOT / "formation_env" / "compiled" / "lanes.py").read_text()  # reformatted
    ast.parse(kernel)
    formatted, original = _generate(copy, tmp_path / "a"), _generate(ROOT, tmp_path / "b")
    assert all(v for k, v in original.items() if k.endswith("_fast"))
    assert formatted == original
