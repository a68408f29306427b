"""Pure, batch-first physics core: parameters, graph maths, dynamics, controllers, integrators."""

from .controllers import (
    CONTROLLERS,
    Adaptive,
    CompiledForm,
    Controller,
    Gradient,
    IdaPbc,
    ZeroController,
    make_controller,
    register_controller,
)
from .dynamics import EdgeOps
from .integrate import METHODS, State
from .params import DAMPING_MODELS, AgentParams, Formation, Scenario
from .presets import PRESETS, make_scenario, paper_tetrahedron, random_formation
from .simulate import DEFAULT_DT, Trajectory, simulate

__all__ = [
    "CONTROLLERS",
    "DAMPING_MODELS",
    "DEFAULT_DT",
    "METHODS",
    "PRESETS",
    "Adaptive",
    "AgentParams",
    "CompiledForm",
    "Controller",
    "EdgeOps",
    "Formation",
    "Gradient",
    "IdaPbc",
    "Scenario",
    "State",
    "Trajectory",
    "ZeroController",
    "make_controller",
    "make_scenario",
    "paper_tetrahedron",
    "random_formation",
    "register_controller",
    "simulate",
]
