"""The task registry: the one place that defines every named task.

A task is a geometry with its agents (a scenario preset of :mod:`formation_env.core.presets`),
the env options it runs with by default (randomisation, stress: actuator limits, parameter
uncertainty, sensor noise) and its Gymnasium name. Every entry point resolves names here:
:func:`formation_env.parallel_env` / :func:`formation_env.env`, the Gymnasium ids (generated from
this registry under the ``formation_env/`` namespace), the vector envs, ``formation-env
simulate | evaluate | reproduce | benchmark`` and the trainers.

``random_<N>`` (N >= 2) is a family: a seeded random minimally rigid framework of N agents.

Adding a task: one :class:`TaskSpec` entry in :data:`TASKS` (plus its test), its ``substeps``
measured with ``benchmarks/accuracy.py`` (``--random-starts 64`` if it starts at random); a new
geometry also needs its preset function in :mod:`formation_env.core.presets`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from .core.params import Scenario
from .core.presets import PRESETS, make_scenario

_RANDOM = re.compile(r"random_(\d+)")
MAX_RANDOM_AGENTS = 20_000
"""Largest ``random_<N>`` (``random_10000`` builds in about 6 s and 0.3 GB; the Henneberg
construction grows faster than linearly)."""


@dataclass(frozen=True)
class TaskSpec:
    """One named task.

    Attributes
    ----------
    name : str
        The task's name (``parallel_env(name)``).
    scenario : str
        Scenario preset: geometry, agents, desired distances, initial condition.
    options : mapping
        Default env options of the task (any :class:`~formation_env.envs.task.EnvConfig` field);
        options given by the caller override them.
    doc : str
        One paragraph: what the task is and why it exists.
    gym_name : str or None
        CamelCase name of the Gymnasium ids ``formation_env/<gym_name>-v2``,
        ``formation_env/<gym_name>Residual-v3`` (:data:`RESIDUAL_VERSIONS`) and
        ``formation_env/<gym_name>Residual-v2`` (and the older versions of :data:`VERSIONS`);
        ``None``: not registered with Gymnasium.
    substeps : mapping
        RK4 substeps per control period by reference controller (``adaptive``, ``ida-pbc``,
        ``gradient``): the fewest of those measured whose zero-residual closed loop stays within
        :data:`ACCURACY_BOUND` of the continuous-time loop over 30 s (``benchmarks/accuracy.py``,
        docs/accuracy.md). :meth:`EnvConfig.make <formation_env.envs.task.EnvConfig.make>` uses
        it when the caller gives no ``substeps`` and the method is RK4; otherwise, and for a
        reference not listed, ``EnvConfig``'s default (5) holds. Measured at the default
        ``dt = 0.05`` s: with another ``dt`` the step is ``dt / substeps``, so pass ``substeps``
        to keep a step size.
    """

    name: str
    scenario: str
    options: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    doc: str = ""
    gym_name: str | None = None
    substeps: Mapping[str, int] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))
        object.__setattr__(self, "substeps", MappingProxyType(dict(self.substeps)))
        if "substeps" in self.options:
            raise ValueError(f"task {self.name!r}: give the integrator's substeps in "
                             "TaskSpec.substeps (by reference), not in options")

    def make_scenario(self, damping: str | None = None, **kwargs: Any) -> Scenario:
        """The task's scenario (geometry and agents) with an optional damping model."""
        return make_scenario(self.scenario, damping=damping, **kwargs)

    @property
    def gym_ids(self) -> tuple[str, ...]:
        """The Gymnasium ids of this task: every version of :data:`VERSIONS`, newest first, in
        force and residual action mode."""
        if self.gym_name is None:
            return ()
        return (*(f"formation_env/{self.gym_name}Residual-{v}" for v in RESIDUAL_VERSIONS),
                *(f"formation_env/{self.gym_name}{mode}-{v}" for v in VERSIONS
                  for mode in ("", "Residual")))


VERSIONS: dict[str, dict[str, Any]] = {
    "v2": {},
    "v1": {"substeps": 5},
    "v0": {"reward": "quadratic", "substeps": 5},
}
"""Versions of the Gymnasium ids, newest first: the options that turn today's defaults into that
version's. v2: each task's integrator substeps from :attr:`TaskSpec.substeps` (the fewest RK4
substeps within :data:`ACCURACY_BOUND` of the continuous-time loop; 2 to 7 by task and
reference). v1: the bounded reward in [0, 1] where a termination earns nothing (and the sensing
and actuation options, off by default), 5 RK4 substeps on every task. v0: the first release
(reward -mean e^2, collision penalty 100), kept by name for comparison."""

RESIDUAL_VERSIONS: dict[str, dict[str, Any]] = {
    "v3": {"reference": "pid", "reference_input": "measured"},
}
"""Versions of the residual-mode ids only, newest first, above those of :data:`VERSIONS`, with
the options they add to the task's own. v3: the residual's base is the sampled-data PID
(:class:`~formation_env.core.controllers.Pid`, designed for the hold at ``dt``) on the agents'
own observations (``reference_input="measured"``), not the privileged continuous-time adaptive
law; a zero residual forms on every tetrahedron task (docs/analytic_baselines.md). The
integrator takes the default 5 RK4 substeps (the base is held over the period, so the plant
under a held force is all that is integrated)."""

ACCURACY_BOUND = 1e-4
"""m: the largest distance between an agent of a task's zero-residual closed loop, at its default
integrator setting, and the same agent of the continuous-time loop over 30 s: from the fixed
start, and for the tasks with random starts on 64 episodes of the task's own distribution
(``benchmarks/accuracy.py --random-starts``). Not met at any setting up to 10 substeps, so left
at 5: ``tetrahedron``/``digital_tetrahedron`` with ``ida-pbc`` (a few episodes pass near
collisions that magnify any error) and ``hard_tetrahedron`` (the actuator saturation costs RK4
its order). docs/accuracy.md has the numbers."""

_RANDOM_TETRA_SUBSTEPS = {"adaptive": 7, "ida-pbc": 5, "gradient": 4}

_HARD = dict(u_sat=50.0, mass_range=(0.8, 1.2), damping_range=(0.5, 2.0), obs_noise=0.01)
_DIGITAL = dict(obs_noise=0.01, obs_delay=1, reference_input="measured")

TASKS: dict[str, TaskSpec] = {t.name: t for t in [
    TaskSpec("paper_tetrahedron", "paper_tetrahedron", {},
             "Section V of the paper: three planar agents and one free agent under gravity on a "
             "regular tetrahedron of side 5 m, Table I's initial condition, nominal parameters "
             "(quadratic damping unless ``damping`` says otherwise).", "PaperTetrahedron",
             {"adaptive": 3, "ida-pbc": 5, "gradient": 3}),
    TaskSpec("tetrahedron", "paper_tetrahedron",
             dict(init="random", damping_range=(0.5, 2.0), mass_range=(0.9, 1.1)),
             "The paper's tetrahedron from random starts (random yaw, shift and perturbation, "
             "random velocities), damping coefficients x U(0.5, 2) and masses x U(0.9, 1.1) per "
             "episode: the controllers keep the nominal values.", "Tetrahedron",
             _RANDOM_TETRA_SUBSTEPS),
    TaskSpec("hard_tetrahedron", "paper_tetrahedron",
             dict(init="random", **_HARD),
             "Where the analytic guarantees break: ``tetrahedron`` with actuator saturation "
             "(|u_i| <= 50 N; the free agent needs m g ~ 39 N to hover), masses x U(0.8, 1.2) "
             "(gravity is compensated with the nominal mass), damping x U(0.5, 2) and 1 cm "
             "sensor noise.", "HardTetrahedron",
             {"adaptive": 5, "ida-pbc": 5, "gradient": 5}),
    TaskSpec("digital_tetrahedron", "paper_tetrahedron",
             dict(init="random", damping_range=(0.5, 2.0), mass_range=(0.9, 1.1), **_DIGITAL),
             "The equal-information digital regime: ``tetrahedron`` as a sampled-data loop sees "
             "it. Control at 20 Hz (dt = 0.05 s, zero-order hold), 1 cm sensor noise, the "
             "observations one control period old (``obs_delay=1``), and the residual mode's "
             "reference acting on those observations (``reference_input='measured'``), so a "
             "residual policy and its base know what the agents know. At 20 Hz alone the sampled "
             "analytic controllers are below 15% success (docs/analytic-limits.md); with the "
             "noise and the delay all three are at 0% (sampled adaptive and "
             "IDA-PBC collide on every seed), while the privileged continuous-time adaptive "
             "controller stays at 100%.",
             "DigitalTetrahedron", _RANDOM_TETRA_SUBSTEPS),
    TaskSpec("triangle", "triangle", {},
             "Three planar agents on an equilateral triangle of side 5 m.", "Triangle",
             {"adaptive": 2, "ida-pbc": 2, "gradient": 2}),
    TaskSpec("square", "square", {},
             "Four planar agents on a square of side 5 m with one diagonal (minimally rigid).",
             "Square", {"adaptive": 3, "ida-pbc": 3, "gradient": 3}),
    TaskSpec("hexagon", "hexagon", {},
             "Six planar agents on a regular hexagon of radius 5 m, ring plus three chords.",
             "Hexagon", {"adaptive": 3, "ida-pbc": 4, "gradient": 3}),
    TaskSpec("octahedron", "octahedron", {},
             "Six free agents under gravity on a regular octahedron (12 edges), 5 m up.",
             "Octahedron", {"adaptive": 3, "ida-pbc": 3, "gradient": 3}),
]}
"""Every named task; ``random_<N>`` tasks are made on demand by :func:`get_task`."""

assert all(t.scenario in PRESETS for t in TASKS.values())


def task_names() -> list[str]:
    """Every task name, in registry order, with the ``random_<N>`` family last."""
    return [*TASKS, "random_<N>"]


def get_task(name: str) -> TaskSpec:
    """The task called ``name`` (or ``random_<N>``); a ``ValueError`` lists every valid name."""
    if isinstance(name, str):
        if name in TASKS:
            return TASKS[name]
        m = _RANDOM.fullmatch(name)
        if m and 2 <= int(m.group(1)) <= MAX_RANDOM_AGENTS:
            return TaskSpec(name, name, {}, f"A seeded random minimally rigid framework of "
                                            f"{m.group(1)} agents (Henneberg 0-extensions).")
    raise ValueError(f"unknown task {name!r}; the tasks are {', '.join(task_names())} "
                     f"(random_<N> with an integer 2 <= N <= {MAX_RANDOM_AGENTS})")


def tasks() -> dict[str, TaskSpec]:
    """The registered tasks by name (the ``random_<N>`` family is not listed: see
    :func:`get_task`)."""
    return dict(TASKS)


def describe(name: str) -> dict[str, Any]:
    """One row of ``formation-env tasks``: agents, dimensions, edges and options of a task."""
    spec = get_task(name)
    sc = spec.make_scenario()
    planar = int(sc.agents.planar.sum())
    return {"name": spec.name, "agents": sc.agents.n_agents, "planar": planar,
            "free": sc.agents.n_agents - planar, "dims": int(sc.agents.n_free.sum()),
            "edges": sc.formation.n_edges, "options": dict(spec.options),
            "substeps": dict(spec.substeps),
            "gym_ids": spec.gym_ids, "doc": spec.doc}
