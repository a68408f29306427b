"""formation_env: multi-agent formation control of port-Hamiltonian point masses.

- :func:`tasks` / :func:`get_task`: the task registry (:mod:`formation_env.task_registry`), the one
  list of named tasks that every entry point reads;
- :func:`parallel_env` / :func:`env`: PettingZoo ParallelEnv and AEC env;
- ``gymnasium.make("formation_env/PaperTetrahedron-v0")``: centralized Gymnasium env
  (ids in :data:`formation_env.registration.ENV_IDS`, generated from the task registry);
- :mod:`formation_env.policies`: the paper's controllers as distributed reference policies;
- :mod:`formation_env.core`: the pure, batch-first physics.
"""

from .core import (
    AgentParams,
    Formation,
    Scenario,
    make_scenario,
    paper_tetrahedron,
    simulate,
)
from .envs import (
    REASONS,
    EnvConfig,
    FormationGymEnv,
    FormationParallelEnv,
    env,
    parallel_env,
    reason_name,
)
from .registration import ENV_IDS, register_envs
from .task_registry import TaskSpec, get_task, tasks

__version__ = "0.1.0"

register_envs()

__all__ = [
    "ENV_IDS",
    "REASONS",
    "AgentParams",
    "EnvConfig",
    "Formation",
    "FormationGymEnv",
    "FormationParallelEnv",
    "Scenario",
    "TaskSpec",
    "__version__",
    "env",
    "get_task",
    "make_scenario",
    "paper_tetrahedron",
    "parallel_env",
    "reason_name",
    "simulate",
    "tasks",
]
