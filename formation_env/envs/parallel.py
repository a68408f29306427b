"""PettingZoo ParallelEnv of the formation problem."""

from __future__ import annotations

import operator
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from ..core import checks
from .actions import ActionCheck, to_real_array
from .arenas import ArenaReserve
from .layout import ObsLayout
from .task import Batch, EnvConfig, FormationTask, closed_error

if TYPE_CHECKING:
    from typing import TypeAlias

    from ..core.params import Scenario
    from ..rendering import FormationRenderer
    from .task import Summary

    AgentObs: TypeAlias = dict[str, np.ndarray]  # one array per agent name
    AgentInfos: TypeAlias = dict[str, dict[str, Any]]  # one info dict per agent name


def pack_actions(actions: object, task: FormationTask) -> np.ndarray:
    """Pack a dict of per-agent actions into a (1, N, 3) float64 array (zero-padded).

    Raises ``ValueError`` naming the agent, the expected shape and what was given, for a
    non-dict, a missing or unknown agent, a wrong shape or a container/dtype that is not a real
    numeric array (:func:`~formation_env.envs.actions.to_real_array`). Finiteness and range are
    checked by :class:`~formation_env.envs.actions.ActionCheck`.
    """
    names = task.names
    if not isinstance(actions, dict):
        raise ValueError(f"actions must be a dict {{agent: array}}, got {type(actions).__name__}")
    if actions.keys() != task.name_set:
        _missing_or_unknown(actions, names)
    if task.n_agents >= _MIN_AGENTS_AT_ONCE:  # with fewer, the loop below is cheaper
        # checked over all agents at once: every action a plain numeric array of its agent's
        # shape; then one copy of them all and one scatter (each entry converted to float64 as
        # by ``out[where] = a`` below)
        # (the shapes from ndim and len: .shape builds a tuple per array)
        values = list(map(actions.__getitem__, names))
        if (set(map(type, values)) == _NDARRAY and set(map(_NDIM, values)) == _ONE
                and list(map(len, values)) == task.action_sizes):
            dtypes = set(map(_DTYPE, values))
            if all(dt.kind in "fiu" for dt in dtypes):
                out = np.zeros((1, task.n_agents, 3))
                out.reshape(-1)[task.action_flat_index] = _joined(values, dtypes)
                return out
    # one agent at a time: converts other containers, raises for the first bad agent
    out = np.zeros((1, task.n_agents, 3))
    for name, shape, where in zip(names, task.action_shapes, task.action_index, strict=True):
        a = actions[name]
        # fast path: a plain numeric array of the right shape
        if type(a) is not np.ndarray or a.shape != shape or a.dtype.kind not in "fiu":
            a = to_real_array(a, f"agent {name!r}", shape)
            if a.shape != shape:
                kind = "planar" if shape[0] == 2 else "free"
                raise ValueError(f"agent {name!r}: action must have shape {shape} ({kind} agent), "
                                 f"got shape {a.shape}")
        out[where] = a
    return out


_MIN_AGENTS_AT_ONCE = 16
_NDARRAY = {np.ndarray}
_NDIM = operator.attrgetter("ndim")
_ONE = {1}
_DTYPE = operator.attrgetter("dtype")


def _joined(values: list[np.ndarray], dtypes: set[np.dtype[Any]]) -> np.ndarray:
    """The entries of 1-D numeric arrays, concatenated (not converted when of one dtype)."""
    if len(dtypes) == 1:
        try:  # contiguous arrays of one dtype: their bytes, joined (the cheapest copy)
            # (an ndarray is a buffer; numpy's stubs do not declare it)
            return np.frombuffer(b"".join(values),  # type: ignore[arg-type]
                                 dtype=next(iter(dtypes)))
        except TypeError:  # one is not contiguous
            pass
    return np.concatenate(values, dtype=np.float64)


class LazySeedBox(spaces.Box):
    """A :class:`gymnasium.spaces.Box` whose ``seed(s)`` takes effect at the first use of its
    generator: the same stream as seeding at once, without building a generator per agent and
    reset (``reset(seed=...)`` seeds 2 N spaces; ~10 us each, most of a seeded reset at 10,000
    agents). ``seed(None)`` and invalid seeds behave as in ``Box`` (at once)."""

    _pending_seed: int | None = None

    def seed(self, seed: int | None = None) -> int | Any:
        if type(seed) is int and seed >= 0:
            self._pending_seed = seed
            self._np_random = None  # type: ignore[assignment]  # (Space's own unset state)
            return seed
        self._pending_seed = None
        return super().seed(seed)

    @property
    def np_random(self) -> np.random.Generator:
        if self._pending_seed is not None:
            seed, self._pending_seed = self._pending_seed, None
            super().seed(seed)
        return super().np_random


def _missing_or_unknown(actions: dict[Any, object], names: Sequence[str]) -> None:
    unknown = [k for k in actions if k not in names]
    if unknown:
        raise ValueError(f"unknown agent(s) {unknown}; the agents are {list(names)}")
    missing = [k for k in names if k not in actions]
    raise ValueError(f"missing action(s) for agent(s) {missing}; every agent must act")


class FormationParallelEnv(ParallelEnv):
    """Distance-based formation control of port-Hamiltonian point masses (PettingZoo, parallel).

    ## Description
    N point masses, some confined to the plane z = 0 (``planar_k``) and some free in 3D under
    gravity (``free_k``), must reach the inter-agent distances d_k of a rigid formation graph
    (the paper's Section V: 3 planar agents and one free agent on a regular tetrahedron of side
    5 m). The physics is the port-Hamiltonian model of the paper, integrated with RK4
    (``substeps`` steps per control period), with each agent's own damping
    R_i(v_i) = diag(c_i) xi(v_i) along its body axes and the planar constraint enforced exactly.
    The paper's controllers are embedded: the reference force u_ref (``reference``: adaptive
    IDA-PBC by default) is computed inside the integrator; in ``"residual"`` mode actions are
    added to it.

    ## Agents
    ``planar_0 .. planar_{P-1}`` then ``free_0 ..`` in the scenario's agent order (for
    ``paper_tetrahedron``: planar_0, planar_1, planar_2 = the paper's pH1-pH3, free_0 = pH4).

    ## Action Space
    ``Box(-1, 1, (n_i,), float32)``: n_i = 2 (x, y) for a planar agent, 3 for a free agent, in the
    agent's frame.

    - ``action_mode="force"``: u_i = u_max * a_i.
    - ``action_mode="residual"``: u_i = u_ref,i + residual_scale * a_i, u_ref evaluated inside
      every integrator stage (continuous-time control); with a = 0 the trajectory is the
      reference controller's.

    With ``u_sat`` the total actuated force of each agent is scaled to norm <= u_sat. Actions
    outside [-1, 1] are clipped with a one-time warning (or rejected with
    ``on_invalid_action="raise"``); NaN/inf, wrong shapes or dtypes, missing or unknown agents
    raise ``ValueError`` and leave the env unchanged.

    ## Observation Space
    ``Box(-inf, inf, (obs_dim_i,), float32)`` per agent, in the agent's frame:

    | block | size | meaning |
    |---|---|---|
    | v | n_i | own velocity (free coordinates), m/s |
    | per neighbour j (ascending index) | 4 | r_ij = q_j - q_i (3, m), distance error \\|r_ij\\| - d_ij (m) |
    | theta (``obs_theta``) | 3 | own adaptive estimate of the damping coefficients |
    | u_ref (``obs_u_ref``) | n_i | the reference controller's force at this state, N |
    | time_left (``obs_time``) | 1 | (max_steps - step) / max_steps |
    | link per neighbour j (``obs_links``) | 2 | valid (1/0), age (periods since received) |

    ``obs_pad=True`` pads every agent's neighbour blocks (and link blocks) with zero blocks up to
    the largest degree among the agents of its kind (planar or free), right after its own ones,
    so that all agents of one kind have one observation shape (as TorchRL's
    ``PettingZooWrapper`` needs to stack them by name prefix); a padding slot's link ``valid`` is
    0 (``obs_pad`` turns ``obs_links`` on and refuses ``obs_links=False``).

    ``obs_noise`` adds Gaussian noise of that std to v and r (the error is computed from the noisy
    r). ``env.obs_layout(agent)`` names every entry.

    ## Rewards
    ``reward="bounded"`` (default, v1): per step in [0, 1]. With e_k = \\|z_k\\| - d_k and the edge
    score s_k = 1 / (1 + (e_k / (0.1 d_k))^2) (1 on the formation, 1/2 at a 10% error):
    ``r_i = (1 - effort_coef) * [(1 - local_ratio) * mean_k s_k + local_ratio * mean_{k incident
    to i} s_k] + effort_coef * (1 - mean_j \\|a_j\\|^2 / n_j)`` (effort_coef in [0, 1]). A
    terminated step (collision, non-finite state) earns 0 and the episode ends: from any state,
    ending the episode never scores more than continuing to the time limit, with any policy.
    ``reward="quadratic"`` (v0, kept for comparison): ``r_i = (1 - local_ratio) * (-mean_k e_k^2)
    + local_ratio * (-mean_{k incident to i} e_k^2) - effort_coef * mean_j \\|a_j\\|^2`` and
    ``- collision_penalty`` on a termination; unbounded below, so crashing can pay.

    ## Sensing and actuation (the same for every controller)
    Each agent's observation is what its sensors deliver: ``obs_noise`` (Gaussian, m and m/s),
    ``sense_radius`` (m; a neighbour farther away is not measured: its block is zero, its link
    ``valid`` entry 0), ``dropout`` (probability that a neighbour's measurement is lost in a
    period: the last received block is held, its link ``age`` counts the periods), ``obs_delay``
    (periods: the measurement taken that many periods earlier). The link blocks
    (``obs_links``, on by default with dropout or a sense radius) follow the other blocks.
    Commands: ``act_delay`` (periods between a command and its application) and
    ``actuator_tau`` (s; first-order lag of the applied force, integrated exactly).
    ``reference_input="measured"``: the embedded reference (residual mode, the u_ref block and
    info) is computed from the agent's own observation at the control rate and held (zero-order
    hold), like any policy's; ``"true"`` (default): from the true state inside every integrator
    stage, which is privileged information. With a measured reference the u_ref block shows the
    force that is actually applied over the next period: the one sampled from the observation
    delivered now (with ``obs_delay`` k, the measurement of k periods ago), which is the next
    step's ``info["u_ref"]`` in the agent's frame.

    ## Starting State
    ``init="fixed"``: the scenario's initial condition (Table I for ``paper_tetrahedron``).
    ``init="random"`` (default of ``tetrahedron``): the target shape turned by a random yaw,
    shifted by up to d/2 in x, y, perturbed uniformly by ``init_noise`` m per coordinate, with
    velocities uniform in ``[-init_speed, init_speed]``; pairs closer than 2 * collision_dist
    are resampled. ``damping_range``/``mass_range`` multiply each true damping coefficient and
    mass by a uniform factor per episode (the controllers keep the nominal values). With
    ``frame="local"`` each agent gets a random yaw per episode.

    ## Episode End
    Termination: two agents closer than ``collision_dist`` (all pairs up to 64 agents, the
    formation's edges above), ``info["reason"] = 1`` (``"collision"``); or a non-finite state,
    2 (``"non_finite"``; the state is restored to the last finite one, observations stay finite).
    Truncation: ``max_steps`` control periods, 3 (``"time_limit"``). All agents end together.
    The codes' names are :data:`~formation_env.envs.task.REASONS` (0: running);
    :func:`~formation_env.envs.task.reason_name` maps a code to its name.

    ## Info
    Per agent: ``edge_errors`` (its incident edges, m; with ``obs_pad`` followed by a 0 per
    padding slot, so every agent of a kind has one shape), ``lambda`` (constraint force, N), ``theta``,
    ``u_ref`` and ``u`` (reference and applied force at the start of the step, world frame, N),
    ``reason`` (int code, see Episode End); and the shared ``V``, ``H``, ``dissipated`` (integral
    of v'R_d v), ``damping_work``, ``effort`` (integral of \\|u\\|^2), ``n_clipped`` (clipped
    agent actions of the episode). Every value is numeric and of a fixed shape per agent, so that
    tensor-based libraries (TorchRL's ``PettingZooWrapper``) take them as they are.

    ## State
    ``state()`` is ``[q.ravel(), p.ravel(), theta.ravel()]`` (float64, 9N), ``state_space``.

    ## Memory
    From ``RESERVE_MIN_AGENTS`` = 2,000 agents on, the env keeps 2.4 kB per agent of CPython's
    small-object arenas mapped while it lives (:mod:`~formation_env.envs.arenas`: 24 MB at
    10,000 agents), so that the arenas of a dropped step's output are not unmapped and mapped
    again for the next one; ``close()`` lets them go.

    ## Arguments
    | argument | default | meaning |
    |---|---|---|
    | scenario | "paper_tetrahedron" | preset name, ``tetrahedron``, ``random_<N>`` or a Scenario |
    | dt | 0.05 | control period (s); actions are held over it |
    | substeps | task's | integrator steps per period: the task's RK4 entry (2 to 7, 1e-4 m) |
    | method | "rk4" | "rk5" (Butcher, order 5) or "euler" (semi-implicit) |
    | damping | "quadratic" | plant damping model: paper, quadratic, linear, none |
    | damping_range, mass_range | None | (lo, hi) random factors per episode |
    | init | scenario's | "fixed" or "random"; init_noise=1.0 m, init_speed=0.5 m/s |
    | frame | "world" | or "local" |
    | action_mode | "force" | or "residual" |
    | reference | "adaptive" | embedded controller: adaptive, ida-pbc, gradient, pid, adaptive-zoh; gamma=1.0 |
    | u_max | 100.0 | force scale in "force" mode, N |
    | residual_scale | 10.0 | residual scale in "residual" mode, N |
    | u_sat | None | actuator limit on each agent's force norm, N |
    | obs_noise | 0.0 | sensor noise std |
    | obs_theta, obs_u_ref, obs_time | False | optional observation blocks |
    | obs_delay, act_delay | 0 | sensing / actuation delay, control periods |
    | dropout | 0.0 | probability of losing a neighbour's measurement per period |
    | sense_radius | None | sensing range, m |
    | obs_links | None | per-neighbour valid/age entries (None: with dropout, sense_radius or obs_pad) |
    | obs_pad | False | pad neighbour slots to the largest degree of the agent's kind (one shape per kind) |
    | actuator_tau | 0.0 | actuator time constant, s (0: none) |
    | reference_input | "true" | "measured": the reference acts on the observations |
    | reward | "bounded" | or "quadratic" (v0) |
    | effort_coef, local_ratio | 0.0 | reward terms |
    | collision_dist, collision_penalty | 0.2, 100.0 | termination threshold (m), v0 penalty |
    | max_steps | 600 | truncation |
    | on_invalid_action | "clip" | or "raise" for actions outside [-1, 1] |
    | backend | "auto" | "numba" (compiled integrator) or "numpy"; same numbers |
    | render_mode | None | "rgb_array" or "human" (matplotlib, optional extra ``plot``) |

    ## Example
    >>> import formation_env
    >>> env = formation_env.parallel_env("paper_tetrahedron")
    >>> obs, infos = env.reset(seed=0)
    >>> obs["planar_0"].shape, obs["free_0"].shape
    ((14,), (15,))

    ## Version History
    - v3 (residual ids only, ``<Name>Residual-v3``): the residual's base is the sampled-data PID
      (``reference="pid"``, designed for the hold at ``dt``) on the agents' own observations
      (``reference_input="measured"``), so a zero residual forms with the agents' information;
      v2's residual base is the privileged continuous-time adaptive law. Force ids stay v2.
    - infos (all versions, no new id: dynamics, rewards and observations are unchanged):
      ``info["reason"]`` is the integer code (it was the name, ``None`` or a string, with the code
      in ``reason_code``, now removed); ``reason_name(info["reason"])`` gives the name.
    - v2: each task's own RK4 substeps by reference (``TaskSpec.substeps``: the fewest within
      1e-4 m of the continuous-time loop over 30 s); v1 had 5 on every task.
    - v1: bounded reward in [0, 1], a termination earns nothing (``reward="bounded"``); the
      sensing and actuation options (off by default: same dynamics and observations as v0).
    - v0: initial release (``reward="quadratic"``).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "name": "formation_v1",
                "is_parallelizable": True, "render_fps": 20}
    _closed = False  # set by close() (a class default: envs pickled before it know it too)

    def __init__(self, scenario: str | Scenario = "paper_tetrahedron", **options: Any) -> None:
        self.task = FormationTask(EnvConfig.make(scenario, **options))
        self.config = self.task.config
        self.render_mode = self.config.render_mode
        self.possible_agents: list[str] = list(self.task.names)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        # every agent's entry False / True, and None (copied per step: a dict's copy takes a
        # fraction of building one key by key, ~28 against ~380 us at 10,000 agents)
        self._flag_dicts = (dict.fromkeys(self.possible_agents, False),
                            dict.fromkeys(self.possible_agents, True))
        self._none_dict: dict[str, Any] = dict.fromkeys(self.possible_agents)
        self.state_space = spaces.Box(-np.inf, np.inf, (9 * self.task.n_agents,), np.float64)
        self.observation_spaces = {
            ag: LazySeedBox(-np.inf, np.inf, (int(self.task.obs_dims[i]),), np.float32)
            for i, ag in enumerate(self.possible_agents)
        }
        self.action_spaces = {
            ag: LazySeedBox(-1.0, 1.0, (int(self.task.n_free[i]),), np.float32)
            for i, ag in enumerate(self.possible_agents)
        }
        self.np_random, _ = seeding.np_random(None)
        self._batch: Batch | None = None
        # of the current state: observations, edge errors, energies
        self._summary: Summary | None = None
        self._check = ActionCheck(self.task.names, self.task.n_free,
                                  self.config.on_invalid_action)
        self._n_clipped = 0
        self._renderer: FormationRenderer | None = None
        self._obs_slices = [slice(int(x), int(x + d)) for x, d in zip(self.task.obs_off,
                                                                      self.task.obs_dims,
                                                                      strict=True)]
        # incident edges of each agent, ascending (grouped by a sort: O(E log E), not O(N E))
        edges = self.task.formation.edges
        node = edges.T.ravel()
        eidx = np.tile(np.arange(edges.shape[0]), 2)
        order = np.lexsort((eidx, node))
        counts = np.bincount(node, minlength=self.task.n_agents)
        # agent i's edges are self._incident_all[self._incident_slices[i]]: one gather per step
        self._incident_all = eidx[order]
        self._err_padded = self.task.layout.padded
        if self._err_padded:  # obs_pad: each agent's edges, then the zero entry E per padding slot
            slots = ObsLayout.slots(self.task.n_free, self.task.neighbours, True)
            starts = np.cumsum(counts) - counts
            n_edges = edges.shape[0]
            self._incident_all = np.concatenate([
                np.append(self._incident_all[s0:s0 + k], np.full(w - k, n_edges))
                for s0, k, w in zip(starts, counts, slots, strict=True)]).astype(np.int64)
            counts = np.array(slots)
        ends = np.cumsum(counts)
        self._incident_slices = [slice(int(e - k), int(e)) for e, k in zip(ends, counts,
                                                                          strict=True)]
        self._arenas: ArenaReserve | None = _arena_reserve(self.task.n_agents)

    def _check_open(self, call: str) -> None:
        """Refuse ``call`` after :meth:`close`."""
        if self._closed:
            raise closed_error(call)

    # -- spaces (built once: the same object on every call) ---------------------------------
    def observation_space(self, agent: str) -> LazySeedBox:
        return self.observation_spaces[self.possible_agents[self._agent_index(agent)]]

    def action_space(self, agent: str) -> LazySeedBox:
        return self.action_spaces[self.possible_agents[self._agent_index(agent)]]

    def _agent_index(self, agent: str) -> int:
        try:
            return self._index[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; the agents are "
                             f"{self.possible_agents}") from None

    def obs_layout(self, agent: str) -> list[str]:
        """Names of the entries of ``agent``'s observation, in order."""
        return self.task.layout.entries(self._agent_index(agent))

    # -- API ---------------------------------------------------------------------------------
    def reset(self, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[AgentObs, AgentInfos]:
        self._check_open("reset()")
        checks.options_dict("options", options)  # no option is read (other keys are ignored)
        if seed is not None:
            seed = checks.seed("seed", seed)
            self.np_random, _ = seeding.np_random(seed)
            for i, agent in enumerate(self.possible_agents):
                self.action_space(agent).seed(seed + 7919 * (i + 1))
                self.observation_space(agent).seed(seed + 104729 * (i + 1))
        self._batch = self.task.sample(self.np_random, 1)
        self.agents = list(self.possible_agents)
        self._n_clipped = 0
        summary = self._summary = self.task.reset_observation(self._batch, self.np_random)
        u_ref = self.task.reference_force(self._batch)
        zeros = np.zeros_like(u_ref)
        return self._obs_dict(summary), self._infos(summary, zeros, zeros[..., 0], u_ref, 0)

    def step(self, actions: dict[str, Any]) -> tuple[
            AgentObs, dict[str, float], dict[str, bool], dict[str, bool], AgentInfos]:
        self._check_open("step()")
        if self._batch is None or not self.agents:
            raise RuntimeError("step() called before reset() or after the episode ended; "
                               "call reset()")
        a, clipped = self._check(pack_actions(actions, self.task))
        self._n_clipped += int(clipped[0])
        tr = self.task.transition(self._batch, a, self.np_random)
        self._summary = tr.summary
        terminated, truncated = bool(tr.terminated[0]), bool(tr.truncated[0])
        code = int(tr.reason[0])
        obs = self._obs_dict(tr.summary)
        infos = self._infos(tr.summary, tr.u, tr.lam, tr.u_ref, code)
        rewards = self._reward_dict(tr.rewards[0])
        terms = self._flag_dicts[terminated].copy()
        truncs = self._flag_dicts[truncated].copy()
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def _reward_dict(self, r: np.ndarray) -> dict[str, float]:
        """``{agent: float}`` of one episode's rewards (N,). A reward shared by every agent
        (the default one: the same bits everywhere) is entered once for all keys."""
        if len(r) >= _MIN_AGENTS_AT_ONCE and r.dtype == np.float64 and r.flags.c_contiguous:
            bits = r.view(np.int64)
            if (bits == bits[0]).all():
                return dict.fromkeys(self._index, float(r[0]))
        return dict(zip(self.possible_agents, r.tolist(), strict=True))

    def _obs_dict(self, summary: Summary) -> AgentObs:
        o = summary.obs[0]
        return {ag: o[s] for ag, s in zip(self.possible_agents, self._obs_slices, strict=True)}

    def _infos(self, summary: Summary, u: np.ndarray, lam: np.ndarray, u_ref: np.ndarray,
               code: int) -> AgentInfos:
        b: Batch = self._batch  # type: ignore[assignment]  # (set by reset(), before any call)
        # every agent's dict: its own entries, then the shared ones (one template, copied). The
        # template is an instance's __dict__, which CPython keeps as a split table: its copies
        # share one table of keys, ~290 bytes per agent instead of ~460 (ordinary dicts still)
        info = vars(_InfoTemplate())
        for key in _OWN_INFO:  # (an update() of the empty dict would copy a combined table)
            info[key] = None
        info.update(self.task.episode_energies(summary.stats.tolist()[0], b.acc.tolist()[0]))
        info["reason"] = code
        info["n_clipped"] = self._n_clipped
        if self._err_padded:  # (padding slots read the appended zero)
            err = np.append(summary.err[0], 0.0)[self._incident_all]
        else:
            err = summary.err[0, self._incident_all]  # each agent's incident edges: a slice
        infos = self._none_dict.copy()  # every key in place: the loop below only replaces
        copy = info.copy
        # every sequence has one entry per agent; not strict: the names run out first, so the
        # arrays' iterators are never run to their end (which raises and catches an IndexError)
        for ag, inc, lam_i, theta_i, u_ref_i, u_i in zip(
                self.possible_agents, self._incident_slices, lam.tolist()[0], b.theta[0].copy(),
                u_ref[0], u[0], strict=False):
            d = infos[ag] = copy()
            d["edge_errors"] = err[inc]
            d["lambda"] = lam_i
            d["theta"] = theta_i
            d["u_ref"] = u_ref_i
            d["u"] = u_i
        return infos

    def state(self) -> np.ndarray:
        self._check_open("state()")
        if self._batch is None:
            raise RuntimeError("state() called before reset()")
        return self.task.state_vector(self._batch)[0]

    def reference_force(self) -> dict[str, np.ndarray]:
        """The embedded reference controller's force at the current state, per agent (world, N)."""
        self._check_open("reference_force()")
        if self._batch is None:
            raise RuntimeError("reference_force() called before reset()")
        u = self.task.reference_force(self._batch)[0]
        return {ag: u[i].copy() for i, ag in enumerate(self.possible_agents)}

    def _current(self, what: str) -> Batch:
        """The current state; a ``RuntimeError`` naming ``what`` before the first reset."""
        if self._batch is None:
            raise RuntimeError(f"{what} read before reset(); call reset() first")
        return self._batch

    @property
    def positions(self) -> np.ndarray:
        """Current positions (N, 3), m (a copy)."""
        return self._current("positions").q[0].copy()

    @property
    def momenta(self) -> np.ndarray:
        """Current momenta (N, 3), kg m/s (a copy)."""
        return self._current("momenta").p[0].copy()

    @property
    def yaw(self) -> np.ndarray:
        """Each agent's frame yaw (N,), rad (0 in the world frame)."""
        return self._current("yaw").yaw[0].copy()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            warnings.warn("render() called with render_mode=None; pass render_mode='rgb_array' "
                          "or 'human'", stacklevel=2)
            return None
        if self._batch is None:
            raise RuntimeError("render() called before reset(); call reset() first")
        if self._renderer is None:
            from ..rendering import FormationRenderer

            self._renderer = FormationRenderer(self.task, self.render_mode)
        summary: Summary = self._summary  # type: ignore[assignment]  # (set with the batch)
        return self._renderer.render(self._batch.q[0], summary.err[0],
                                     int(self._batch.steps[0]) * self.config.dt)

    def close(self) -> None:
        """Release the renderer and the arena reserve; the env then neither steps nor resets
        (``step()``, ``state()``, ``reset()`` say it is closed). Closing twice is fine."""
        self._closed = True
        self._arenas = None  # (the memory it kept mapped goes back with its arenas)
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_renderer"] = None
        return d


#: From this many agents on, an env keeps pymalloc's arenas for two steps' output mapped
#: (:mod:`~formation_env.envs.arenas`): 2,400 bytes an agent, twice what a step returns (with
#: less, 1,200 bytes at 10,000 agents, a step still took ~1,150 page faults; with 1,800, 19).
RESERVE_MIN_AGENTS = 2_000
RESERVE_BYTES_PER_AGENT = 2_400


def _arena_reserve(n_agents: int) -> ArenaReserve | None:
    """The env's arena reserve (None below :data:`RESERVE_MIN_AGENTS`, where a step's output
    takes a few arenas and none was seen to be unmapped)."""
    if n_agents < RESERVE_MIN_AGENTS:
        return None
    return ArenaReserve(RESERVE_BYTES_PER_AGENT * n_agents)


class _InfoTemplate:
    """Holder of the per-step info template (see ``FormationParallelEnv._infos``)."""


_OWN_INFO = ("edge_errors", "lambda", "theta", "u_ref", "u")


def parallel_env(scenario: str | Scenario = "paper_tetrahedron",
                 **options: Any) -> FormationParallelEnv:
    """The PettingZoo ParallelEnv (see :class:`FormationParallelEnv` for the options)."""
    return FormationParallelEnv(scenario, **options)


class _FormationAEC(parallel_to_aec_wrapper):
    """PettingZoo's ``parallel_to_aec`` conversion, which also refuses a step after ``close()``
    for every agent (the conversion steps the ParallelEnv only at the last agent's turn)."""

    def step(self, action: Any) -> None:
        self.env._check_open("step()")
        super().step(action)


def env(scenario: str | Scenario = "paper_tetrahedron",
        **options: Any) -> OrderEnforcingWrapper:
    """The AEC form, through PettingZoo's ``parallel_to_aec`` conversion (wrapped in its
    ``OrderEnforcingWrapper``, as ``parallel_to_aec`` does)."""
    return OrderEnforcingWrapper(_FormationAEC(parallel_env(scenario, **options)))
