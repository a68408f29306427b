"""Environments: PettingZoo ParallelEnv / AEC, centralized Gymnasium env, batched envs."""

from .gym_env import FormationGymEnv
from .parallel import FormationParallelEnv, env, pack_actions, parallel_env
from .task import REASONS, EnvConfig, FormationTask, reason_name
from .vector import FormationVectorEnv

__all__ = [
    "REASONS",
    "EnvConfig",
    "FormationGymEnv",
    "FormationParallelEnv",
    "FormationTask",
    "FormationVectorEnv",
    "pack_actions",
    "env",
    "parallel_env",
    "reason_name",
]
