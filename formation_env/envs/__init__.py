"""Environments: PettingZoo ParallelEnv / AEC, centralized Gymnasium env, batched envs."""

from .gym_env import FormationGymEnv
from .parallel import FormationParallelEnv, check_actions, env, parallel_env
from .task import ENV_SCENARIOS, REASONS, EnvConfig, FormationTask

__all__ = [
    "ENV_SCENARIOS",
    "REASONS",
    "EnvConfig",
    "FormationGymEnv",
    "FormationParallelEnv",
    "FormationTask",
    "check_actions",
    "env",
    "parallel_env",
]
