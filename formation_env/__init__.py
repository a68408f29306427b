"""formation_env: multi-agent formation control of port-Hamiltonian point masses."""

from .core import (
    AgentParams,
    Formation,
    Scenario,
    make_scenario,
    paper_tetrahedron,
    simulate,
)

__version__ = "0.1.0"

__all__ = [
    "AgentParams",
    "Formation",
    "Scenario",
    "__version__",
    "make_scenario",
    "paper_tetrahedron",
    "simulate",
]
