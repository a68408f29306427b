"""The groups of :class:`~formation_env.envs.task.EnvConfig`'s options, one per part of the task.

The flat options of :class:`~formation_env.envs.task.EnvConfig` are the user interface and the
source of truth: they are what ``gymnasium.make(id, obs_noise=0.01)``, ``parallel_env(...)``,
``--set obs_noise=0.01``, :meth:`EnvConfig.make <formation_env.envs.task.EnvConfig.make>` and a
saved policy's ``env_options`` name, and where they are validated. After validation the config
builds one frozen group of each kind below from its own (validated, normalised) fields, and the
parts of :class:`~formation_env.envs.task.FormationTask` take the group they need:

- ``integration`` (:class:`Integration`): dt, substeps, method, backend; read by the period.
- ``plant`` (:class:`Plant`): damping, damping_range, mass_range; the scenario and ``sample``.
- ``initial`` (:class:`Initial`): init, init_noise, init_speed; ``sample``.
- ``controller`` (:class:`Reference`): reference, gamma, reference_input; the reference.
- ``sensing`` (:class:`SensingOptions`): obs_noise, obs_delay, dropout, sense_radius, obs_links,
  obs_pad, obs_theta, obs_u_ref, obs_time; :class:`~formation_env.envs.sensing.Sensing`.
- ``actuation`` (:class:`ActuationOptions`): action_mode, u_max, residual_scale, u_sat,
  act_delay, actuator_tau, on_invalid_action; :class:`~formation_env.envs.actuation.Actuation`.
- ``rewards`` (:class:`RewardOptions`): reward, effort_coef, local_ratio, collision_penalty;
  :class:`~formation_env.envs.rewards.Reward`.
- ``episode`` (:class:`Episode`): max_steps, collision_dist; the period's judgement and
  ``sample``.

``scenario``, ``frame`` (observations and actions alike) and ``render_mode`` stay on the config
itself. A group is never built by hand from user input: change an option with
``dataclasses.replace(config, obs_noise=...)`` (which validates again and rebuilds the groups).
Every option is in exactly one group (or one of the three above), which
``tests/test_config_groups.py`` checks.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any


@dataclass(frozen=True)
class Integration:
    """How a control period is integrated: ``substeps`` steps of ``method`` over ``dt`` s, on
    ``backend`` (``"auto"``, ``"numba"``, ``"numpy"``)."""

    dt: float
    substeps: int
    method: str
    backend: str

    @property
    def h(self) -> float:
        """The integrator's step, ``dt / substeps``, s."""
        return self.dt / self.substeps


@dataclass(frozen=True)
class Plant:
    """The plant's damping model (None: the task's) and the ranges of the per-episode random
    factors of damping and mass (None: fixed)."""

    damping: str | None
    damping_range: tuple[float, float] | None
    mass_range: tuple[float, float] | None


@dataclass(frozen=True)
class Initial:
    """Initial conditions: ``init`` (``"fixed"``, ``"random"``, None: the task's), the position
    perturbation ``init_noise`` (m) and the velocity range ``init_speed`` (m/s) of random ones."""

    init: str | None
    init_noise: float
    init_speed: float


@dataclass(frozen=True)
class Reference:
    """The embedded reference controller: its name, its adaptation gain ``gamma`` and what it
    acts on (``reference_input``: ``"true"`` or ``"measured"``)."""

    reference: str
    gamma: float
    reference_input: str

    @property
    def measured(self) -> bool:
        """Whether the reference acts on the observations, sampled and held."""
        return self.reference_input == "measured"


@dataclass(frozen=True)
class SensingOptions:
    """The sensor model: noise (m, m/s), delay (periods), neighbour dropout probability, sensing
    radius (m, None: unlimited) and the optional observation blocks that are on (``obs_pad``: the
    neighbour slots padded to the largest degree of the agent's kind)."""

    obs_noise: float
    obs_delay: int
    dropout: float
    sense_radius: float | None
    obs_links: bool
    obs_pad: bool
    obs_theta: bool
    obs_u_ref: bool
    obs_time: bool

    @property
    def model(self) -> bool:
        """Whether the neighbour blocks go through the sensing model (dropout, a radius, the
        link blocks)."""
        return bool(self.dropout > 0 or self.sense_radius is not None or self.obs_links)

    @property
    def needs_rng(self) -> bool:
        """Whether the sensor model draws random numbers (noise, dropout) at every step."""
        return bool(self.obs_noise > 0 or self.dropout > 0)


@dataclass(frozen=True)
class ActuationOptions:
    """From an action to the force on the plant: the mode (``"force"``, ``"residual"``), the
    force per unit action of each mode (N), the saturation (N, None: none), the command delay
    (periods), the actuator's time constant (s, 0: none) and what an invalid action does."""

    action_mode: str
    u_max: float
    residual_scale: float
    u_sat: float | None
    act_delay: int
    actuator_tau: float
    on_invalid_action: str

    @property
    def scale(self) -> float:
        """Force per unit action of the mode, N."""
        return self.u_max if self.action_mode == "force" else self.residual_scale


@dataclass(frozen=True)
class RewardOptions:
    """The reward (``"bounded"``, ``"quadratic"``), its effort weight, its local share and the
    quadratic reward's termination penalty."""

    reward: str
    effort_coef: float
    local_ratio: float
    collision_penalty: float


@dataclass(frozen=True)
class Episode:
    """When an episode ends: after ``max_steps`` control periods, or when two agents come
    closer than ``collision_dist`` m."""

    max_steps: int
    collision_dist: float


GROUPS: dict[str, type] = {
    "integration": Integration, "plant": Plant, "initial": Initial, "controller": Reference,
    "sensing": SensingOptions, "actuation": ActuationOptions, "rewards": RewardOptions,
    "episode": Episode,
}
"""Attribute name on the config -> group class."""

UNGROUPED = ("scenario", "frame", "render_mode")
"""The options that stay on the config itself."""


def build_groups(config: Any) -> dict[str, Any]:
    """The groups of ``config`` (any object with the options as attributes), by attribute
    name."""
    return {attr: cls(**{f.name: getattr(config, f.name) for f in fields(cls)})
            for attr, cls in GROUPS.items()}
