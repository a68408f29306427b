"""Gymnasium registry ids.

Each id exists twice: ``formation_env/<Name>-v0`` (namespaced, after ``import formation_env``)
and ``<Name>-v0`` (so that ``gymnasium.make("formation_env:<Name>-v0")`` imports and finds it).
"""

from __future__ import annotations

import gymnasium

ENTRY_POINT = "formation_env.envs.gym_env:FormationGymEnv"
MAX_EPISODE_STEPS = 600

# name -> (scenario, options)
ENV_IDS: dict[str, tuple[str, dict]] = {}
for _name, _scenario in [
    ("PaperTetrahedron", "paper_tetrahedron"),
    ("Tetrahedron", "tetrahedron"),
    ("Triangle", "triangle"),
    ("Square", "square"),
    ("Hexagon", "hexagon"),
    ("Octahedron", "octahedron"),
]:
    ENV_IDS[f"{_name}-v0"] = (_scenario, {})
    ENV_IDS[f"{_name}Residual-v0"] = (_scenario, {"action_mode": "residual"})


def register_envs() -> None:
    """Register every id (idempotent)."""
    for env_id, (scenario, options) in ENV_IDS.items():
        for full in (f"formation_env/{env_id}", env_id):
            if full in gymnasium.registry:
                continue
            gymnasium.register(
                id=full,
                entry_point=ENTRY_POINT,
                max_episode_steps=MAX_EPISODE_STEPS,
                kwargs={"scenario": scenario, "max_steps": MAX_EPISODE_STEPS, **options},
            )
