"""Evaluate policies on held-out seeds: the same as ``formation-env evaluate``.

    python -m baselines.evaluate --scenario hard_tetrahedron --seeds 100 \\
        --policies zero adaptive ida-pbc gradient runs/<run>/model.zip \\
        --out-dir results/hard --markdown baselines/RESULTS.md

Policies: ``zero``, ``adaptive``, ``ida-pbc``, ``gradient`` (the continuous-time controllers,
inside the integrator), ``policy:<name>[@<dt>]`` (the distributed force-mode policies of
:mod:`formation_env.policies`), a model saved by these scripts (its run directory, or
``model.zip`` with its ``model.json``: :mod:`formation_env.saved`), or ``module:function`` (a
factory of any other policy with ``act(observations) -> actions``). The library code is
:mod:`formation_env.evaluation`.
"""

from __future__ import annotations

import sys

from formation_env.cli import main

if __name__ == "__main__":
    sys.exit(main(["evaluate", *sys.argv[1:]]))
