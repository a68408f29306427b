"""The regimes and configurations of the learned-controller benchmark, and its finished runs:
what the suite (:mod:`baselines.suite`) trains and the report (:mod:`baselines.report`) reads."""

from __future__ import annotations

from pathlib import Path

REGIMES = {"tetrahedron": "Tetrahedron", "digital_tetrahedron": "DigitalTetrahedron"}
"""Regime task -> its Gymnasium name."""

CONFIGS = {
    "ippo": ("decentralized PPO", lambda g: ["--env", f"formation_env/{g}-v1"]),
    "ppo": ("centralized PPO", lambda g: ["--env", f"formation_env/{g}-v1",
                                          "--view", "centralized"]),
    "rippo_true": ("residual PPO (true-state base)",
                   lambda g: ["--env", f"formation_env/{g}Residual-v1",
                              "--env-kwargs", "reference_input", "true"]),
    "rippo_measured": ("residual PPO (measured base)",
                       lambda g: ["--env", f"formation_env/{g}Residual-v1",
                                  "--env-kwargs", "reference_input", "measured"]),
    "rippo_pid": ("residual PPO (sampled PID base)",
                  lambda g: ["--env", f"formation_env/{g}Residual-v3"]),
}
"""Configuration -> (label, vec_ppo.py arguments for a regime's Gymnasium name)."""


def done_runs(root: Path) -> list[Path]:
    """The finished runs under ``root``: the run directories with a ``summary.json``."""
    return sorted(p.parent for p in root.glob("*/summary.json"))
