"""Gymnasium ids, generated from the task registry (:mod:`formation_env.task_registry`).

Every task with a ``gym_name`` gets ``formation_env/<Name>-v2`` (force mode),
``formation_env/<Name>Residual-v3`` (residual mode on the sampled-data PID base with the agents'
information, :data:`~formation_env.task_registry.RESIDUAL_VERSIONS`) and
``formation_env/<Name>Residual-v2`` (residual mode on the privileged continuous-time adaptive
base), in the ``formation_env`` namespace only, and the same with ``-v1`` (5 RK4 substeps on
every task) and ``-v0`` (also the first release's reward)
(:data:`~formation_env.task_registry.VERSIONS`).
``gymnasium.make_vec(id, num_envs, vectorization_mode="vector_entry_point")`` gives the native
batched :class:`~formation_env.envs.vector.FormationVectorEnv`.
Without importing the package first: ``gymnasium.make("formation_env:formation_env/<Name>-v0")``
(Gymnasium imports the module named before the colon).
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium

from .task_registry import RESIDUAL_VERSIONS, TASKS, VERSIONS

ENTRY_POINT = "formation_env.envs.gym_env:FormationGymEnv"
VECTOR_ENTRY_POINT = "formation_env.envs.vector:FormationVectorEnv"
MAX_EPISODE_STEPS = 600

ENV_IDS: dict[str, tuple[str, dict[str, Any]]] = {}
"""Every registered id -> (task name, options the id adds to the task's own)."""
for _task in TASKS.values():
    if _task.gym_name is not None:
        for _v, _opts in RESIDUAL_VERSIONS.items():
            ENV_IDS[f"formation_env/{_task.gym_name}Residual-{_v}"] = (
                _task.name, {"action_mode": "residual", **_opts})
        for _v, _opts in VERSIONS.items():
            ENV_IDS[f"formation_env/{_task.gym_name}-{_v}"] = (_task.name, dict(_opts))
            ENV_IDS[f"formation_env/{_task.gym_name}Residual-{_v}"] = (
                _task.name, {"action_mode": "residual", **_opts})


def register_envs() -> None:
    """Register every id of :data:`ENV_IDS` (idempotent). An id already taken by another entry
    point is left alone, with a warning that names it."""
    for env_id, (task, options) in ENV_IDS.items():
        if env_id in gymnasium.registry:
            if gymnasium.registry[env_id].entry_point != ENTRY_POINT:
                warnings.warn(f"gymnasium id {env_id!r} is already registered by "
                              f"{gymnasium.registry[env_id].entry_point!r}; formation_env did "
                              "not register it", stacklevel=2)
            continue
        gymnasium.register(
            id=env_id,
            entry_point=ENTRY_POINT,
            vector_entry_point=VECTOR_ENTRY_POINT,
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs={"scenario": task, "max_steps": MAX_EPISODE_STEPS, **options},
        )
