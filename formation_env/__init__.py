"""formation_env: multi-agent formation control of port-Hamiltonian point masses.

- :func:`parallel_env` / :func:`env`: PettingZoo ParallelEnv and AEC env;
- ``gymnasium.make("formation_env/PaperTetrahedron-v0")``: centralized Gymnasium env
  (ids in :data:`formation_env.registration.ENV_IDS`);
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
from .envs import EnvConfig, FormationGymEnv, FormationParallelEnv, env, parallel_env
from .registration import ENV_IDS, register_envs

__version__ = "0.1.0"

register_envs()

__all__ = [
    "ENV_IDS",
    "AgentParams",
    "EnvConfig",
    "Formation",
    "FormationGymEnv",
    "FormationParallelEnv",
    "Scenario",
    "__version__",
    "env",
    "make_scenario",
    "paper_tetrahedron",
    "parallel_env",
    "simulate",
]
