"""Batch-first environment logic shared by the PettingZoo, Gymnasium and vectorised envs.

:class:`FormationTask` holds an :class:`EnvConfig` and turns batches of episodes (B formations at
once) into observations, rewards and terminations by calling the physics core. The envs only
validate actions and convert between dicts and arrays.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np

from ..compiled import CompiledLoop, CompiledPeriod, Observer, use_compiled
from ..core import checks
from ..core.controllers import CONTROLLERS, Adaptive, make_controller
from ..core.dynamics import EdgeOps, hamiltonian, kinetic_energy, spring_energy, to_body
from ..core.integrate import METHODS, State, rates, step
from ..core.params import DAMPING_MODELS, AgentParams, Scenario
from ..core.presets import validate_scenario
from ..task_registry import get_task
from .actuation import Actuation
from .batch import N_STATS, Batch, Stat, Summary, Transition
from .batch import STATS_FIELDS as STATS_FIELDS  # re-exported: its old home
from .layout import NBR_SIZE, OBS_OPTIONS, ObsLayout
from .options import (
    ActuationOptions,
    Episode,
    Initial,
    Integration,
    Plant,
    Reference,
    RewardOptions,
    SensingOptions,
    build_groups,
)
from .period import (
    FusedPeriod,
    Period,
    SteppedPeriod,
    fits_pairwise_block,
    scores_default_reward,
)
from .rewards import ERROR_SCALE, REWARDS, Reward, incidence_rows
from .sensing import Rng, Sensing

ACTION_MODES = ("force", "residual")
FRAMES = ("world", "local")
INITS = ("fixed", "random")
ON_INVALID = ("clip", "raise")

FORCE_LIMIT = 1e6
"""Largest force scale accepted for ``u_max``, ``residual_scale`` and ``u_sat``, N."""
FACTOR_LIMITS = (1e-3, 1e3)
"""Range of the random factors of ``mass_range`` and ``damping_range``."""

# option -> (lo, hi, lo excluded); every number must be finite and inside its interval, which
# keeps every state reachable in one control period finite.
_REAL_LIMITS = {
    "dt": (0.0, 10.0, True),
    "init_noise": (0.0, 1e3, False),
    "init_speed": (0.0, 1e3, False),
    "gamma": (0.0, 1e6, True),
    "u_max": (0.0, FORCE_LIMIT, True),
    "residual_scale": (0.0, FORCE_LIMIT, True),
    "obs_noise": (0.0, 100.0, False),
    "effort_coef": (0.0, 1e6, False),
    "local_ratio": (0.0, 1.0, False),
    "collision_dist": (0.0, 100.0, False),
    "collision_penalty": (0.0, 1e9, False),
    "actuator_tau": (0.0, 100.0, False),
}
_REAL_LIMITS_OPEN_TOP = {"dropout": (0.0, 1.0)}  # [0, 1): a link that always drops is no link
# option -> (lo, hi): substeps beyond 1000 per period would make one step take seconds
_INT_LIMITS = {"substeps": (1, 1000), "max_steps": (1, 10**8), "obs_delay": (0, 100),
               "act_delay": (0, 100)}
REFERENCE_INPUTS = ("true", "measured")
"""What the embedded reference acts on in residual mode: ``"true"`` (the true state, inside every
integrator stage: privileged) or ``"measured"`` (the agent's own observation, sampled at the
control rate and held: the information a learned policy has)."""
_FLAGS = OBS_OPTIONS


@dataclass(frozen=True)
class EnvConfig:
    """Options of the formation environments (all documented in the env docstrings).

    Times in s, forces in N, lengths in m.

    The flat fields are the source of truth: every env, id, ``--set`` and saved ``env_options``
    names them, and they are validated here. The validated fields are then grouped by the part
    of :class:`FormationTask` that reads them (:mod:`formation_env.envs.options`), as frozen
    read-only attributes rebuilt with every config: ``integration`` (dt, substeps, method,
    backend), ``plant`` (damping, damping_range, mass_range), ``initial`` (init, init_noise,
    init_speed), ``controller`` (reference, gamma, reference_input), ``sensing`` (obs_noise,
    obs_delay, dropout, sense_radius and the optional blocks), ``actuation`` (action_mode,
    u_max, residual_scale, u_sat, act_delay, actuator_tau, on_invalid_action), ``rewards``
    (reward, effort_coef, local_ratio, collision_penalty) and ``episode`` (max_steps,
    collision_dist). ``dataclasses.replace(config, **changes)`` validates and groups again.
    """

    scenario: str | Scenario = "paper_tetrahedron"
    dt: float = 0.05
    substeps: int = 5
    method: str = "rk4"
    damping: str | None = None
    damping_range: tuple[float, float] | None = None
    mass_range: tuple[float, float] | None = None
    init: str | None = None
    init_noise: float = 1.0
    init_speed: float = 0.5
    frame: str = "world"
    action_mode: str = "force"
    reference: str = "adaptive"
    gamma: float = 1.0
    u_max: float = 100.0
    residual_scale: float = 10.0
    u_sat: float | None = None
    obs_noise: float = 0.0
    obs_theta: bool = False
    obs_u_ref: bool = False
    obs_time: bool = False
    obs_delay: int = 0
    dropout: float = 0.0
    sense_radius: float | None = None
    obs_links: bool | None = None
    obs_pad: bool = False
    act_delay: int = 0
    actuator_tau: float = 0.0
    reference_input: str = "true"
    reward: str = "bounded"
    effort_coef: float = 0.0
    local_ratio: float = 0.0
    collision_dist: float = 0.2
    collision_penalty: float = 100.0
    max_steps: int = 600
    on_invalid_action: str = "clip"
    backend: str = "auto"
    render_mode: str | None = None

    if TYPE_CHECKING:  # the groups: not fields (read-only per instance), built in __post_init__
        integration: ClassVar[Integration]
        plant: ClassVar[Plant]
        initial: ClassVar[Initial]
        controller: ClassVar[Reference]
        sensing: ClassVar[SensingOptions]
        actuation: ClassVar[ActuationOptions]
        rewards: ClassVar[RewardOptions]
        episode: ClassVar[Episode]

    def __post_init__(self) -> None:
        def put(name: str, value: object) -> None:
            object.__setattr__(self, name, value)

        if not isinstance(self.scenario, (str, Scenario)):
            raise TypeError(f"scenario must be a task name (str) or a Scenario, got "
                            f"{type(self.scenario).__name__}")
        for name, (lo, hi, lo_open) in _REAL_LIMITS.items():
            put(name, checks.real(name, getattr(self, name), lo, hi, lo_open=lo_open))
        for name, (lo, hi) in _REAL_LIMITS_OPEN_TOP.items():
            put(name, checks.real(name, getattr(self, name), lo, hi, hi_open=True))
        put("obs_pad", checks.flag("obs_pad", self.obs_pad))
        if (self.obs_pad and self.obs_links is not None
                and not checks.flag("obs_links", self.obs_links)):
            raise ValueError("obs_pad=True needs the link blocks (their valid entry 0 tells a "
                             "padding slot from a neighbour at zero offset): leave obs_links "
                             "unset or set it True, got obs_links=False")
        if self.obs_links is None:  # the link blocks come with what makes them informative
            put("obs_links", self.obs_pad or bool(self.dropout) or self.sense_radius is not None)
        for name, (lo, hi) in _INT_LIMITS.items():
            put(name, checks.integer(name, getattr(self, name), lo, hi))
        for name in _FLAGS:
            put(name, checks.flag(name, getattr(self, name)))
        for name in ("damping_range", "mass_range"):
            put(name, checks.real_range(name, getattr(self, name), *FACTOR_LIMITS))
        if self.u_sat is not None:
            put("u_sat", checks.real("u_sat", self.u_sat, 0.0, FORCE_LIMIT, lo_open=True))
        if self.sense_radius is not None:
            put("sense_radius", checks.real("sense_radius", self.sense_radius, 0.0, 1e6,
                                            lo_open=True))
        checks.choice("reference_input", self.reference_input, REFERENCE_INPUTS)
        checks.choice("reward", self.reward, REWARDS)
        if self.reward == "bounded" and self.effort_coef > 1.0:
            raise ValueError(f"effort_coef must be in [0, 1] with reward='bounded' (it weighs "
                             f"the effort term of a reward in [0, 1]), got {self.effort_coef!r}")
        checks.choice("method", self.method, METHODS)
        checks.choice("damping", self.damping, DAMPING_MODELS, allow_none=True)
        checks.choice("init", self.init, INITS, allow_none=True)
        checks.choice("frame", self.frame, FRAMES)
        checks.choice("action_mode", self.action_mode, ACTION_MODES)
        checks.choice("reference", self.reference, tuple(c for c in CONTROLLERS if c != "zero"))
        checks.choice("on_invalid_action", self.on_invalid_action, ON_INVALID)
        checks.choice("backend", self.backend, ("auto", "numba", "numpy"))
        checks.choice("render_mode", self.render_mode, ("rgb_array", "human"), allow_none=True)
        for attr, group in build_groups(self).items():  # built from the validated options
            put(attr, group)

    @classmethod
    def make(cls, scenario: str | Scenario = "paper_tetrahedron", **options: Any) -> EnvConfig:
        """Config for a task of :mod:`formation_env.task_registry` (its default options, then
        ``options``) or for a :class:`~formation_env.core.params.Scenario`.

        Without ``substeps``, an RK4 task takes its substeps for the chosen reference from
        :attr:`TaskSpec.substeps <formation_env.task_registry.TaskSpec.substeps>` (the fewest
        within 1e-4 m of the continuous-time loop); a Scenario, another method or a task without
        an entry takes the field's default (5). The entry follows ``reference`` in every action
        mode: it was measured on the residual loop with the reference on the true state, the
        fastest of them, so in force mode and with ``reference_input="measured"`` (the plant
        under a held force) it is conservative."""
        fields = cls.__dataclass_fields__
        unknown = sorted(set(options) - set(fields))
        if unknown:
            raise ValueError(f"unknown option(s) {unknown}; valid options are {sorted(fields)}")
        if isinstance(scenario, str):
            spec = get_task(scenario)
            options = {**spec.options, **options}
            method = options.get("method", fields["method"].default)
            ref = options.get("reference", fields["reference"].default)
            # a bad method or reference is left to the checks, which name it
            if ("substeps" not in options and isinstance(method, str) and method == "rk4"
                    and isinstance(ref, str)):
                sub = spec.substeps.get(ref)
                if sub is not None:
                    options["substeps"] = sub
        return cls(scenario=scenario, **options)


STATE_LIMIT = 1e6
"""Positions, momenta or estimates beyond this magnitude end an episode as ``non_finite``."""

REASONS = (None, "collision", "non_finite", "time_limit")
"""Names of the episode-end codes ``info["reason"]`` (an int in every env and kernel): 0 running
(``None``), 1 ``"collision"``, 2 ``"non_finite"`` (a non-finite or escaping state), 3
``"time_limit"``. :func:`reason_name` maps a code to its name."""


def reason_name(code: object) -> str | None:
    """The name of an episode-end code: ``REASONS[code]`` (``None`` while running).

    Parameters
    ----------
    code : int or integer array of size 1
        ``info["reason"]`` of any env of the package (a Python int, a NumPy integer, or a
        one-element array or tensor as TorchRL returns it).

    Returns
    -------
    str or None
        ``"collision"``, ``"non_finite"``, ``"time_limit"``, or ``None`` for 0 (running).

    Raises
    ------
    ValueError
        If ``code`` is not one of 0, 1, 2, 3.
    """
    try:
        value = int(code.item() if hasattr(code, "item") else code)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        value = None
    if value is None or not 0 <= value < len(REASONS) or value != code:
        raise ValueError(f"reason code must be one of 0..{len(REASONS) - 1} "
                         f"({', '.join(f'{i} {n}' for i, n in enumerate(REASONS))}), got {code!r}")
    return REASONS[value]


def closed_error(call: str) -> RuntimeError:
    """The error of ``call`` (``"step()"``, ``"state()"``, ...) on an env after its ``close()``:
    a closed env neither steps nor resets again (every view says so alike)."""
    return RuntimeError(f"{call} called after close(): the env is closed; build a new one")


class FormationTask:
    """Observations, actions, rewards and terminations for batches of one formation problem.

    The task composes its parts, each built from its group of the config
    (:mod:`formation_env.envs.options`):

    - ``sensor`` (:class:`~formation_env.envs.sensing.Sensing`): sensor noise, the neighbour
      model (dropout, sensing radius, link blocks), the observation delay, the own-state blocks;
    - ``actuator`` (:class:`~formation_env.envs.actuation.Actuation`): action to force, action
      delay, actuator lag (saturation is applied in the integrator);
    - ``period`` (:class:`~formation_env.envs.period.Period`): one control period, step by step
      (:class:`~formation_env.envs.period.SteppedPeriod`) or as one compiled call
      (:class:`~formation_env.envs.period.FusedPeriod`);
    - ``reward`` (:class:`~formation_env.envs.rewards.Reward`).

    What stays here: the scenario and its reference controller, the observation layout, the
    measurement of a state (:meth:`summarize`), sampling episodes (:meth:`sample`) and the
    order in which a :meth:`transition` runs the parts (then the put-back of a state that
    stopped being finite, then :meth:`sense`, then the reward).
    """

    def __init__(self, config: EnvConfig):
        self.config = cfg = config
        if isinstance(cfg.scenario, Scenario):
            # a user's scenario gets the checks every preset passes: connected, realisable,
            # infinitesimally rigid, distances in range
            scenario = validate_scenario(cfg.scenario)
            if cfg.damping is not None:
                scenario = scenario.with_damping(cfg.damping)
        else:
            spec = get_task(cfg.scenario)
            scenario = spec.make_scenario(damping=cfg.damping or "quadratic")
        self.scenario = scenario
        self.name = cfg.scenario if isinstance(cfg.scenario, str) else scenario.name
        self.init = cfg.init or (spec.options.get("init", "fixed")
                                 if isinstance(cfg.scenario, str) else "fixed")
        self.agents = a = scenario.agents
        self.formation = f = scenario.formation
        self.n_agents = n = a.n_agents
        self.names = a.names
        self.n_free = a.n_free
        self.free_mask = a.free_mask
        self.ops = EdgeOps(f.edges, n)
        kw = {k: getattr(cfg, k) for k in CONTROLLERS[cfg.reference].env_options}
        self.reference = make_controller(cfg.reference, f, a, **kw)
        self.h = cfg.integration.h
        # reference_input="measured": the reference acts on the observations, sampled at the
        # control rate (FormationTask.sense); the integrator then carries no controller
        self.measured = cfg.reference_input == "measured"
        self._loop_controller = None if self.measured else self.reference
        # a reference in the integrator without a compiled form runs on the numpy path ("auto",
        # one warning); a sampled reference is numpy code between compiled periods
        self.use_numba = use_compiled(cfg.backend, self._loop_controller, "reference")
        if self.use_numba:
            self.loop = CompiledLoop(a, f, self._loop_controller, cfg.u_sat)
        self.sensing = cfg.sensing.model
        """Whether the neighbour blocks go through the sensing model (:meth:`sense`)."""
        self.needs_rng = cfg.sensing.needs_rng
        """Whether the sensor model draws random numbers (noise, dropout) at every step."""
        self.rotate = cfg.frame == "local"
        # neighbour pairs (i, j) in observation order, and edge index of each pair
        nbrs = f.neighbours(n)
        self.neighbours = nbrs
        self.degree = np.array([len(x) for x in nbrs])
        edge_of = {}
        for k, (i, j) in enumerate(f.edges.tolist()):
            edge_of[(i, j)] = edge_of[(j, i)] = k
        self.pair_i = np.concatenate([np.full(len(x), i) for i, x in enumerate(nbrs)]).astype(int)
        self.pair_j = np.concatenate(nbrs).astype(int)
        self.pair_edge = np.array([edge_of[(i, j)] for i, j in zip(self.pair_i, self.pair_j,
                                                                     strict=True)], dtype=int)
        self.pair_start = np.concatenate([[0], np.cumsum(self.degree)])
        self.pair_d = f.d[self.pair_edge]
        # observation layout per agent: every offset below is read from it
        self.layout = lay = ObsLayout.build(self.names, self.n_free, nbrs, cfg)
        self.obs_dims = np.array(lay.dims)
        self.obs_max = int(self.obs_dims.max())
        self.obs_off = np.array(lay.offset, dtype=np.int64)
        self.obs_total = lay.total
        self._padded = lay.padded
        self.sensor = Sensing(cfg.sensing, lay, self.pair_i, self.pair_j, a.free_mask,
                              self.rotate, cfg.max_steps)
        """The sensing model (noise, neighbour model, delay, own-state blocks)."""
        self._v_scatter = lay.scatter("v")
        self._v_col = lay.starts("v")
        self._nbr_col = lay.neighbour_starts()  # (P,) in pair order
        self._nbr_cols = self.sensor.nbr_cols  # (P, 4)
        self.pair_K = f.K[self.pair_edge]
        law = self.reference.law_formation  # the spring law of the sampled reference
        self._law_K, self._law_ell = law.K[self.pair_edge], law.ell
        # incident edges per agent, for the local reward; sparse above the size where EdgeOps
        # goes sparse too
        self.incidence_abs = incidence_rows(f.edges, n, self.ops.dense)
        # pairs checked for collisions: all pairs up to 64 agents, the edges above
        if n <= 64:
            self._pi, self._pj = (x.astype(np.int64) for x in np.triu_indices(n, 1))
        else:
            self._pi, self._pj = self.ops.i, self.ops.j
        self._adaptive = isinstance(self.reference, Adaptive)
        self._gamma = (np.ascontiguousarray(self.reference.gamma)
                       if isinstance(self.reference, Adaptive) else np.ones((n, 3)))
        self.n_free = np.ascontiguousarray(self.n_free, dtype=np.int64)
        self.action_shapes = [(int(k),) for k in self.n_free]
        self.action_sizes = [int(k) for k in self.n_free]
        """Each agent's action length (its shape is ``(size,)``)."""
        self.action_index = [(0, i, slice(0, int(k))) for i, k in enumerate(self.n_free)]
        """Where agent i's action goes in a packed (1, N, 3) array."""
        self.action_flat_index = np.concatenate([3 * i + np.arange(int(k))
                                                 for i, k in enumerate(self.n_free)])
        """The same for all agents' actions concatenated in agent order, into the flattened
        (1, N, 3) array."""
        self.action_flat_index.flags.writeable = False
        self.name_set = frozenset(self.names)
        self.n_edges = f.n_edges
        """The formation's number of edges."""
        self.actuator = Actuation(cfg.actuation, a.free_mask, self.rotate, cfg.dt)
        """The actuation model (action to force, action delay, actuator lag)."""
        self.reward = Reward(cfg.rewards, f.d, self.incidence_abs, self.free_mask, self.n_free,
                             int(Stat.TEAM_REWARD))
        """The reward (:mod:`formation_env.envs.rewards`)."""
        self.pair_start = self.pair_start.astype(np.int64)
        if self.use_numba:
            self.observer = Observer(
                a.planar, self.n_free, self._v_col, a.g, self._gamma, self._adaptive, self.pair_i,
                self.pair_j, self._nbr_col, self.pair_d, self.pair_start, self.ops.i, self.ops.j,
                f.d, f.K, f.ell, self._pi, self._pj)
        self._apply = cfg.action_mode == "residual" and not self.measured
        """Whether the integrator adds the embedded reference to the input."""
        self.senses = self.sensing or bool(cfg.obs_delay) or self.measured
        """Whether :meth:`sense` changes anything (sensing, a delay or a sampled reference)."""
        self.period: Period = self._make_period()
        """One control period (:mod:`formation_env.envs.period`): one compiled call with numba
        and the reference inside the integrator, else step by step."""
        self.fused = self.period.fused
        """Whether a control period is one compiled call
        (:class:`~formation_env.envs.period.FusedPeriod`)."""

    def _make_period(self) -> Period:
        """The period backend of this task: numba without a sampled reference runs a control
        period as one compiled call (integrate, then observe the new state; it also scores the
        default reward); a sampled reference updates theta in between, so it steps."""
        cfg, f = self.config, self.formation
        if self.use_numba and not self.measured:
            scored = scores_default_reward(cfg.reward, cfg.local_ratio, cfg.effort_coef,
                                           f.n_edges)
            kernel = CompiledPeriod(
                self.loop, self.observer, cfg.substeps, self.h, cfg.method, self.rotate,
                self._apply, cfg.actuator_tau, STATE_LIMIT, cfg.collision_dist, cfg.max_steps,
                ERROR_SCALE * f.d if scored else None, noiseless=not cfg.obs_noise > 0)
            own = self._fill_own_blocks_now if self.sensor.own_blocks else None
            return FusedPeriod(kernel, self.sensor, self.actuator, self.summary_arrays, own)
        theta_rate_dt = cfg.dt if self.measured and self.reference.adaptive else None
        return SteppedPeriod(self.advance, self.summarize, self.actuator, cfg.episode,
                             STATE_LIMIT, theta_rate_dt, self.use_numba)

    def _fill_own_blocks_now(self, obs: np.ndarray, b: Batch) -> None:
        """The own-state blocks of the current state into ``obs``, in place."""
        self.sensor.fill_own_blocks(obs, b, self._u_ref_body(b))

    def compiled_rollout_applies(self) -> bool:
        """Whether the fused compiled period can run a whole rollout of this task under a
        constant zero action in one compiled call
        (:func:`~formation_env.compiled.period.rollout_periods`): a fused period that scores the
        default reward, and nothing on the step that needs Python (no sensor randomness, action
        delay, actuator lag, optional observation blocks, sensing model or sampled reference), at
        most :data:`~formation_env.compiled.reduce.PAIRWISE_BLOCK` agents and edges. Then
        :attr:`period` is a :class:`~formation_env.envs.period.FusedPeriod` (the rollout calls its
        ``kernel`` with :meth:`kernel_inputs`)."""
        cfg = self.config
        period = self.period
        return bool(
            isinstance(period, FusedPeriod) and period.kernel.scored
            and cfg.reward == "bounded" and not cfg.local_ratio and not cfg.effort_coef
            and not self.needs_rng and not cfg.act_delay and cfg.actuator_tau == 0
            and not self.sensor.own_blocks and not self.measured and not self.senses
            and cfg.reference_input == "true" and fits_pairwise_block(self.n_agents)
            and fits_pairwise_block(self.n_edges))

    def kernel_inputs(self, b: Batch, rng: Rng = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The compiled kernels' sensor noise ``nv`` (B, N, 3), ``nr`` (B, P, 3) (drawn from
        ``rng``) and the frames' ``cos, sin`` of yaw (B, N)
        (:meth:`Sensing.kernel_inputs <formation_env.envs.sensing.Sensing.kernel_inputs>`)."""
        return self.sensor.kernel_inputs(b.yaw, rng)

    # ----------------------------------------------------------------------------------------
    def obs_layout(self, i: int) -> list[tuple[str, int]]:
        """Named entries of agent i's observation, in order, each with its size (1); the blocks
        are in ``layout``."""
        return [(e, 1) for e in self.layout.entries(i)]

    # ----------------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, batch: int) -> Batch:
        """Initial state and episode parameters of ``batch`` episodes, from ``rng`` only."""
        cfg, a, sc = self.config, self.agents, self.scenario
        n = self.n_agents
        m = np.broadcast_to(a.m, (batch, n)).copy()
        c = np.broadcast_to(a.c, (batch, n, 3)).copy()
        if cfg.mass_range is not None:
            m *= rng.uniform(*cfg.mass_range, size=(batch, n))
        if cfg.damping_range is not None:
            c *= rng.uniform(*cfg.damping_range, size=(batch, n, 3))
        yaw = (rng.uniform(-np.pi, np.pi, size=(batch, n)) if self.rotate
               else np.zeros((batch, n)))
        if self.init == "fixed":
            q = np.broadcast_to(sc.q0, (batch, n, 3)).copy()
            p = np.broadcast_to(sc.p0, (batch, n, 3)).copy()
        else:
            q = np.empty((batch, n, 3))
            for b in range(batch):
                q[b] = self._random_positions(rng)
            v = rng.uniform(-cfg.init_speed, cfg.init_speed, size=(batch, n, 3))
            v[:, a.planar, 2] = 0.0
            p = v * m[..., None]
        theta = np.broadcast_to(
            self.reference.theta0 if isinstance(self.reference, Adaptive) else 0.0, (batch, n, 3)
        ).copy()
        n_pairs = self.pair_i.size if self.sensing else 0
        return Batch(q, p, theta, np.zeros((batch, 3)), m, c, yaw, np.zeros(batch, dtype=int),
                     held=np.zeros((batch, n_pairs, NBR_SIZE)), age=np.zeros((batch, n_pairs)),
                     valid=np.zeros((batch, n_pairs)),
                     obs_hist=np.zeros((batch, cfg.obs_delay, self.obs_total), np.float32),
                     cmd_hist=np.zeros((batch, cfg.act_delay, n, 3)),
                     u_lag=np.zeros((batch, n, 3)), u_meas=np.zeros((batch, n, 3)),
                     theta_dot_meas=np.zeros((batch, n, 3)))

    def _random_positions(self, rng: np.random.Generator) -> np.ndarray:
        """Target shape turned by a random yaw, shifted, and perturbed; no pair too close."""
        cfg, a, sc = self.config, self.agents, self.scenario
        q_star = sc.q_star if sc.q_star is not None else sc.q0
        centre = q_star.mean(axis=0)
        centre[2] = 0.0
        scale = float(np.median(self.formation.d))
        for _ in range(1000):
            phi = rng.uniform(-np.pi, np.pi)
            cph, sph = np.cos(phi), np.sin(phi)
            rot = np.array([[cph, -sph, 0.0], [sph, cph, 0.0], [0.0, 0.0, 1.0]])
            shift = np.append(rng.uniform(-0.5 * scale, 0.5 * scale, size=2), 0.0)
            q = (q_star - centre) @ rot.T + centre + shift
            q = q + rng.uniform(-cfg.init_noise, cfg.init_noise, size=q.shape)
            q[a.planar, 2] = 0.0
            zz = q[self._pi] - q[self._pj]
            if np.sqrt(np.min(np.sum(zz * zz, axis=-1))) > 2.0 * cfg.collision_dist:
                return q
        raise RuntimeError(
            f"could not sample an initial condition with all agents more than "
            f"{2 * cfg.collision_dist} m apart; lower init_noise or collision_dist"
        )

    # ----------------------------------------------------------------------------------------
    def _plant(self, b: Batch) -> AgentParams:
        """The batch's plant: the agents' parameters with each episode's masses and damping
        ((B, N) and (B, N, 3), where :class:`AgentParams` holds (N,) and (N, 3)); the dynamics
        functions broadcast over the leading batch axis."""
        a = self.agents
        return cast("AgentParams", SimpleNamespace(
            m=b.m, c=b.c, planar=a.planar, g=a.g, R_d=a.R_d, damping=a.damping,
            free_mask=a.free_mask))

    def _yaw(self, b: Batch) -> np.ndarray | None:
        return b.yaw if self.rotate else None

    def action_to_force(self, action: np.ndarray, b: Batch) -> np.ndarray:
        """Scale (B, N, 3) actions in [-1, 1] (zero-padded) and turn them into the world frame
        (:meth:`Actuation.to_force <formation_env.envs.actuation.Actuation.to_force>`)."""
        return self.actuator.to_force(action, b.yaw)

    def advance(self, b: Batch, u_ext: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integrate one control period in place; returns ``(u, lam, u_ref)`` at its start.

        ``u_ext`` (B, N, 3, world frame) is the command held over the period; with
        ``actuator_tau > 0`` the actuator's output follows it as a first-order lag from
        ``b.u_lag``, integrated exactly (the exponential is evaluated at every stage time).
        """
        cfg = self.config
        apply = self._apply
        tau = cfg.actuator_tau
        if self.use_numba:
            return self.loop.advance(b.q, b.p, b.theta, b.acc, cfg.substeps, self.h, cfg.method,
                                     np.ascontiguousarray(u_ext), m=b.m, c=b.c,
                                     yaw=self._yaw(b), apply_controller=apply, u_lag=b.u_lag,
                                     tau=tau)
        st = State(b.q, b.p, b.theta, b.acc)
        info = None
        plant = self._plant(b)
        for k in range(cfg.substeps):
            u_in: np.ndarray | Callable[[float], np.ndarray] = u_ext
            if tau > 0:
                def lagged(t: float, t0: float = k * self.h, x0: np.ndarray = b.u_lag
                           ) -> np.ndarray:
                    return u_ext + (x0 - u_ext) * np.exp(-(t0 + t) / tau)
                u_in = lagged
            st, inf = step(st, self.h, plant, self._loop_controller, u_in, cfg.u_sat, cfg.method,
                           yaw=self._yaw(b), apply_controller=apply)
            info = info or inf
        b.q[...], b.p[...], b.theta[...], b.acc[...] = st
        assert info is not None  # substeps >= 1
        return info.u, info.lam, info.u_ref

    def summary_arrays(self, nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fresh ``(obs, err, stats)`` arrays of a summary of ``nb`` episodes: (B, total) float32,
        (B, E), (B, 7). With padding slots (``obs_pad``) ``obs`` starts as zeros: nothing writes
        the padding columns."""
        alloc = np.zeros if self._padded else np.empty
        return (alloc((nb, self.obs_total), dtype=np.float32),
                np.empty((nb, self.n_edges)), np.empty((nb, N_STATS)))

    def reference_force(self, b: Batch) -> np.ndarray:
        """The reference controller's force (B, N, 3) at the current state (world frame); with
        ``reference_input="measured"`` the one sampled from the current observations."""
        if self.measured:
            return b.u_meas.copy()
        if self.use_numba:
            q, p, th, acc = (np.array(x, copy=True) for x in (b.q, b.p, b.theta, b.acc))
            return self.loop.advance(q, p, th, acc, 0, self.h, self.config.method, None, m=b.m,
                                     c=b.c, yaw=self._yaw(b))[2]
        _, info = rates(State(b.q, b.p, b.theta, b.acc), self._plant(b), self.reference,
                        yaw=self._yaw(b))
        return info.u_ref

    # ----------------------------------------------------------------------------------------
    def summarize(self, b: Batch, rng: Rng = None) -> Summary:
        """Observations (flat), edge errors and energies of a batch, in one pass.

        Agent i's observation is ``obs[:, obs_off[i]:obs_off[i] + obs_dims[i]]``.
        """
        nb = b.q.shape[0]
        obs, err, stats = self.summary_arrays(nb)
        if self.use_numba:
            nv, nr, cy, sy = self.sensor.kernel_inputs(b.yaw, rng)
            self.observer.observe(b.q, b.p, b.theta, b.c, b.m, cy, sy, self.rotate, nv, nr, obs,
                                  err, stats)
        else:
            self._summarize_numpy(b, self.sensor.noise(nb, rng), obs, err, stats)
        if self.sensor.own_blocks:
            self.sensor.fill_own_blocks(obs, b, self._u_ref_body(b))
        return Summary(obs, err, stats)

    def _u_ref_body(self, b: Batch) -> np.ndarray | None:
        """The u_ref block's values (agent frame), or None when the block is off."""
        if not self.config.obs_u_ref:
            return None
        return to_body(self.reference_force(b), self._yaw(b))

    def _summarize_numpy(self, b: Batch, noise: tuple[np.ndarray, np.ndarray] | None,
                         obs: np.ndarray, err: np.ndarray, stats: np.ndarray) -> None:
        """The numpy twin of :func:`formation_env.compiled.observe.observe_batch`."""
        nb = b.q.shape[0]
        v = b.p / b.m[..., None]
        v[:, self.agents.planar, 2] = 0.0
        r = b.q[:, self.pair_j] - b.q[:, self.pair_i]  # (B, P, 3)
        if noise is not None:
            v = v + noise[0]
            r = r + noise[1]
        if self.rotate:
            v = to_body(v, b.yaw)
            r = to_body(r, b.yaw[:, self.pair_i])
        rel = np.concatenate([r, (np.sqrt(np.sum(r * r, axis=-1)) - self.pair_d)[..., None]],
                             axis=-1)
        agent, axis, col = self._v_scatter
        obs[:, col] = v[:, agent, axis]
        obs[:, self._nbr_cols] = rel
        z = self.ops.gather(b.q)
        err[...] = np.sqrt(np.sum(z * z, axis=-1)) - self.formation.d
        stats[:, Stat.KINETIC] = kinetic_energy(b.p, b.m)
        stats[:, Stat.SPRING] = spring_energy(b.q, self.formation, self.ops)
        if self._adaptive:
            dth = b.theta - b.c
            stats[:, Stat.ESTIMATE] = np.sum(dth * dth / (2.0 * self._gamma), axis=(-2, -1))
        else:
            stats[:, Stat.ESTIMATE] = 0.0
        stats[:, Stat.GRAVITY] = hamiltonian(b.q, b.p, self._plant(b)) - stats[:, Stat.KINETIC]
        zz = b.q[:, self._pi] - b.q[:, self._pj]
        stats[:, Stat.MIN_DISTANCE] = np.sqrt(np.min(np.sum(zz * zz, axis=-1), axis=-1))
        x = np.concatenate([b.q.reshape(nb, -1), b.p.reshape(nb, -1), b.theta.reshape(nb, -1)],
                           axis=1)
        with np.errstate(invalid="ignore"):
            stats[:, Stat.MAX_ABS_STATE] = np.where(np.isnan(x).any(axis=1), np.nan,
                                                    np.abs(x).max(axis=1))
            stats[:, Stat.TEAM_REWARD] = -np.mean(err * err, axis=-1)

    # -- the sensing model ------------------------------------------------------------------------
    def sense(self, b: Batch, summary: Summary, rng: Rng = None, first: bool = False
              ) -> Summary:
        """Turn fresh measurements into what the agents observe, in place; returns ``summary``.

        ``summary.obs`` holds the measurement of the current state (with ``obs_noise``). Then, in
        this order: a neighbour beyond ``sense_radius`` (true distance) is not measured: its
        block is zero and its link ``valid`` entry 0; a neighbour measurement within range is
        lost with probability ``dropout`` (drawn from the episode's generator): its last
        received block is held and its ``age`` grows by one period; ``obs_delay`` k delivers the
        measurement taken k periods earlier (the own-state blocks theta, u_ref, time_left are
        not measurements and stay current). With ``reference_input="measured"`` the reference's
        force and estimate rate are then sampled from the delivered observation
        (:meth:`sampled_reference`) and held over the next period. ``first``: an episode start
        (no earlier measurement: lost neighbours are masked, the delay line is filled with the
        first measurement).
        """
        cfg = self.config
        obs = summary.obs
        sensor = self.sensor
        if sensor.model:
            sensor.links(b, obs, rng, first)
        if sensor.delay_periods:
            sensor.delay(b, obs, first)
            if sensor.own_blocks:  # own state: current (a sampled u_ref is filled just below)
                if self.measured:
                    sensor.fill_own_blocks(obs, b, None, skip=("u_ref",))
                else:
                    sensor.fill_own_blocks(obs, b, self._u_ref_body(b))
        if self.measured:
            u_body, theta_dot = self.sampled_reference(obs, b)
            b.u_meas[...] = to_body(u_body, b.yaw, inverse=True) if self.rotate else u_body
            b.theta_dot_meas[...] = 0.0 if theta_dot is None else theta_dot
            if cfg.obs_u_ref:
                agent, entry, col = sensor.own_blocks["u_ref"]
                obs[:, col] = u_body[:, agent, entry]
        return summary

    def sampled_reference(self, obs: np.ndarray, b: Batch
                          ) -> tuple[np.ndarray, np.ndarray | None]:
        """The reference controller's sampled-data form from the observations (B, total):
        ``(u, theta_dot)`` (B, N, 3) in each agent's frame, each agent from its own velocity and
        its neighbour blocks only (a masked neighbour, a zero block, exerts no spring force)."""
        nb = obs.shape[0]
        vb = np.zeros((nb, self.n_agents, 3))
        agent, entry, col = self._v_scatter
        vb[:, agent, entry] = obs[:, col]
        r = obs[:, self._nbr_cols[:, :3]].astype(np.float64)  # (B, P, 3): r_ij measured
        r2 = np.sum(r * r, axis=-1)
        K, ell = self._law_K, self._law_ell
        if ell == 2:
            coef = K * (r2 - self.pair_d ** 2)
        else:
            nr = np.sqrt(r2)
            with np.errstate(divide="ignore", invalid="ignore"):
                coef = K * (nr ** ell - self.pair_d ** ell) * nr ** (ell - 2)
            coef = np.where(r2 > 0, coef, 0.0)
        spring = np.add.reduceat(coef[..., None] * r, self.pair_start[:-1], axis=1)
        theta = b.theta if self.reference.adaptive else None
        return self.reference.sampled(vb, spring, theta)

    def reset_observation(self, b: Batch, rng: Rng = None) -> Summary:
        """The first observation of new episodes (measurement, then :meth:`sense`)."""
        return self.sense(b, self.summarize(b, rng), rng, first=True)

    def observe(self, b: Batch, rng: Rng = None) -> list[np.ndarray]:
        """Per-agent observations: a list of N float32 arrays of shape (B, obs_dim_i)."""
        obs = self.summarize(b, rng).obs
        return [obs[:, o:o + d] for o, d in zip(self.obs_off, self.obs_dims, strict=True)]

    def edge_errors(self, b: Batch) -> np.ndarray:
        """:math:`\\|z_k\\| - d_k`, (B, E), m."""
        z = self.ops.gather(b.q)
        return np.sqrt(np.sum(z * z, axis=-1)) - self.formation.d

    def rewards(self, summary: Summary, action: np.ndarray) -> np.ndarray:
        """Per-agent rewards (B, N) of a summarised state (:mod:`formation_env.envs.rewards`)."""
        return self.reward(summary.err, summary.stats, action)

    @staticmethod
    def energies(stats: np.ndarray, acc: np.ndarray) -> dict[str, np.ndarray]:
        """V (Lyapunov function of the reference closed loop), H (plant), integrals; each (B,)."""
        return FormationTask.episode_energies(stats.T, acc.T.copy())

    @staticmethod
    def episode_energies(stats: np.ndarray, acc: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`energies` from the columns of ``stats`` and ``acc``: one episode's rows as
        floats (``stats[b].tolist()``, ``acc[b].tolist()``) give floats, the same sums."""
        kin = stats[Stat.KINETIC]
        return {"V": kin + stats[Stat.SPRING] + stats[Stat.ESTIMATE],
                "H": kin + stats[Stat.GRAVITY],
                "dissipated": acc[0], "damping_work": acc[1], "effort": acc[2]}

    def state_vector(self, b: Batch) -> np.ndarray:
        """Global state ``[q.ravel(), p.ravel(), theta.ravel()]`` per episode, (B, 9N) float64."""
        nb = b.q.shape[0]
        return np.concatenate([b.q.reshape(nb, -1), b.p.reshape(nb, -1),
                               b.theta.reshape(nb, -1)], axis=-1)

    def transition(self, b: Batch, action: np.ndarray, rng: Rng = None) -> Transition:
        """Apply validated actions (B, N, 3) in [-1, 1] for one control period, in place.

        An episode whose state stops being finite is put back to its state before the period
        (so observations stay finite) and terminated with reason ``non_finite``. ``rng`` draws the
        sensor noise of the new observations (see :meth:`summarize`).
        """
        u_ext = self.actuator.to_force(action, b.yaw)
        measured = self.measured
        if measured:
            u_ref_start = b.u_meas.copy()
            if self.actuator.residual:
                u_ext = u_ext + u_ref_start
        if self.actuator.delay_periods:  # the command of act_delay periods ago acts now
            u_ext = self.actuator.delay(b, u_ext)
        u, lam, u_ref, summary, outcome, rewards = self.period(b, u_ext, rng)
        if measured:
            u_ref = u_ref_start
        reason, terminated, truncated = outcome
        # (np.count_nonzero: the cheapest "any" of a small bool array)
        ended = np.count_nonzero(terminated)
        if ended:
            bad = reason == 2  # put back to the start of the period: observe that state
            if np.count_nonzero(bad):
                idx = np.flatnonzero(bad)
                sub_rng = (rng if rng is None or isinstance(rng, np.random.Generator)
                           else [rng[int(i)] for i in idx])
                fix = self.summarize(b.take(idx), sub_rng)
                summary.obs[idx], summary.err[idx], summary.stats[idx] = (fix.obs, fix.err,
                                                                          fix.stats)
        if self.senses:
            self.sense(b, summary, rng)
        if rewards is None:
            rewards = self.reward(summary.err, summary.stats, action)
        if ended:
            self.reward.end(rewards, terminated)
        return Transition(rewards, terminated, truncated, reason, u, lam, u_ref, summary)
