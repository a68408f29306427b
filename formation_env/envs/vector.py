"""Batched envs: :class:`FormationVectorEnv`, a ``gymnasium.vector.VectorEnv`` on the batched stepper.

B formations of one task step as one batch (:class:`~formation_env.envs.batched.BatchedEpisodes`):
no Python loop over environments, no second physics. Registered as the ``vector_entry_point`` of
every Gymnasium id, so ``gymnasium.make_vec("formation_env/Tetrahedron-v0", num_envs=64,
vectorization_mode="vector_entry_point")`` returns it.

Views:

- ``view="centralized"``: one row per formation, observations and actions concatenated over agents
  exactly as :class:`~formation_env.envs.gym_env.FormationGymEnv`; reward = mean over agents. Row b
  is that env reset with seed ``seed + b``, bit for bit (noise, frames and resets included).
- ``view="grouped"``: agents grouped by kind, as TorchRL and BenchMARL expect: observations and
  actions are ``Dict`` spaces ``{"planar": (n_planar, obs), "free": (n_free, obs)}`` (a group's
  observations zero-padded to its longest), the reward is the team mean and
  ``infos["agent_rewards"]`` holds the per-agent rewards per group.

Autoreset (``autoreset_mode``, :class:`gymnasium.vector.AutoresetMode`): ``NEXT_STEP`` (default:
the step after a done resets that formation, its action is ignored unchecked (NaN there is no
error, as ``SyncVectorEnv`` never passes it on), reward 0), ``SAME_STEP`` (a
done formation is reset at once; its last observation and info are in ``infos["final_obs"]`` and
``infos["final_info"]``) or ``DISABLED`` (call ``reset(options={"reset_mask": mask})``). A reset
by mask is ``SyncVectorEnv``'s: a seed reseeds the masked formations only, the others go on with
their generators. After ``close()``, ``step()``, ``state()`` and ``reset()`` raise
``RuntimeError`` ("the env is closed").

Infos (arrays over the batch, Gymnasium's ``"_key"`` masks beside them): ``reason`` (int code into
:data:`~formation_env.envs.task.REASONS`: 0 running, 1 collision, 2 non-finite, 3 time limit),
``max_error`` (max_k \\|e_k\\|, m) and ``n_clipped`` (clipped agent actions of the episode).

Every ``step`` returns new arrays, which the env never writes to afterwards (they are handed out
without a copy; a reset writes into a copy of the stepper's summary). A ``reset`` by mask
returns the other formations' rows as they are in the last step's observations.

The Stable-Baselines3 ``VecEnv`` is :class:`formation_env.envs.sb3.FormationVecEnv` (also
importable from here; SB3 is imported only when it is used).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..compiled.jit import available
from ..compiled.reduce import mean_rows, row_max_abs, unpack_columns
from ..core import checks
from .actions import ActionCheck, to_real_array
from .batched import BatchedEpisodes
from .task import EnvConfig, FormationTask, closed_error

if TYPE_CHECKING:
    from ..core.params import Scenario
    from .task import Summary

VIEWS = ("centralized", "grouped")
KINDS = ("planar", "free")
_UNPACKED = (np.dtype(np.float32), np.dtype(np.float64))  # compiled unpacking of actions

VecObs: TypeAlias = np.ndarray | dict[str, np.ndarray]
"""A batch of observations or actions: (B, ...) in the centralized view, by group in the
grouped one."""


class FormationVectorEnv(VectorEnv[VecObs, VecObs, np.ndarray]):
    """B formations of one task as a Gymnasium ``VectorEnv`` (see the module docstring).

    Parameters
    ----------
    num_envs : int
        Number of formations B, 1 to :data:`~formation_env.envs.batched.MAX_NUM_ENVS` (2**20).
    scenario : str or Scenario
        A task of :mod:`formation_env.task_registry` or a Scenario.
    view : {"centralized", "grouped"}
    autoreset_mode : AutoresetMode or its value ("NextStep", "SameStep", "Disabled")
    max_episode_steps : int, optional
        The episode length that ``gymnasium.make_vec`` passes (the registered 600, or the
        caller's). With ``max_steps`` as well, the smaller one ends an episode, as with
        ``gymnasium.make`` (its ``TimeLimit`` over the env's own ``max_steps``).
    **options
        Env options (:class:`~formation_env.envs.task.EnvConfig`).
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, scenario: str | Scenario = "paper_tetrahedron",
                 view: str = "centralized",
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 max_episode_steps: int | None = None, **options: Any) -> None:
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, "
                             f"got {autoreset_mode!r}") from None
        if max_episode_steps is not None:
            # gymnasium.make_vec passes the registered 600 unless told otherwise, next to the
            # registered max_steps: the smaller one ends an episode, as gymnasium.make's
            # TimeLimit does over a single env with its own max_steps
            k = checks.integer("max_episode_steps", max_episode_steps, 1, 10**8)
            if "max_steps" in options:
                m = checks.integer("max_steps", options["max_steps"], 1, 10**8)
                if m > k:
                    import warnings

                    warnings.warn(f"max_steps={m} is cut to max_episode_steps={k} (what "
                                  "gymnasium.make_vec passes: the registered length unless "
                                  "given); pass max_episode_steps to lengthen episodes",
                                  UserWarning, stacklevel=2)
                k = min(k, m)
            options["max_steps"] = k
        if options.pop("render_mode", None) is not None:
            raise ValueError("FormationVectorEnv does not render; use a single env to render")
        self.task = task = FormationTask(EnvConfig.make(scenario, **options))
        self.episodes = BatchedEpisodes(task, num_envs)
        self.num_envs = self.episodes.num_envs
        self.view = view
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode
        self.render_mode = None
        self._check = ActionCheck(task.names, task.n_free, task.config.on_invalid_action)
        self._n_clipped = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=bool)
        n_free = task.n_free
        if view == "centralized":
            self.single_observation_space = spaces.Box(-np.inf, np.inf, (task.obs_total,),
                                                       np.float32)
            self.single_action_space = spaces.Box(-1.0, 1.0, (int(n_free.sum()),), np.float32)
            self._act_agent = np.concatenate([np.full(int(k), i) for i, k in enumerate(n_free)])
            self._act_axis = np.concatenate([np.arange(int(k)) for k in n_free])
            self._act_flat = 3 * self._act_agent + self._act_axis
        else:
            self.groups = {k: np.flatnonzero(task.agents.planar == (k == "planar"))
                           for k in KINDS}
            self.groups = {k: v for k, v in self.groups.items() if v.size}
            self._width = {k: int(task.obs_dims[idx].max()) for k, idx in self.groups.items()}
            self.single_observation_space = spaces.Dict({
                k: spaces.Box(-np.inf, np.inf, (idx.size, self._width[k]), np.float32)
                for k, idx in self.groups.items()})
            self.single_action_space = spaces.Dict({
                k: spaces.Box(-1.0, 1.0, (idx.size, 2 if k == "planar" else 3), np.float32)
                for k, idx in self.groups.items()})
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    # -- conversions ---------------------------------------------------------------------------
    def _obs(self, obs_flat: np.ndarray, copy: bool = True) -> VecObs:
        """The observations of the view from the flat ones; ``copy=False`` hands ``obs_flat``
        itself out in the centralized view (for the arrays of a step, which the stepper never
        writes to again)."""
        if self.view == "centralized":
            return obs_flat.copy() if copy else obs_flat
        task, out = self.task, {}
        for k, idx in self.groups.items():
            o = np.zeros((obs_flat.shape[0], idx.size, self._width[k]), np.float32)
            for g, i in enumerate(idx):
                off, d = int(task.obs_off[i]), int(task.obs_dims[i])
                o[:, g, :d] = obs_flat[:, off:off + d]
            out[k] = o
        return out

    def _actions(self, actions: object, ignored: np.ndarray | None = None) -> np.ndarray:
        """The packed (B, N, 3) actions, checked and clipped. ``ignored`` (B,) bool: formations
        whose actions are not used (being autoreset in NEXT_STEP mode): their rows are zeros,
        so that whatever they hold (NaN, out of range) is neither rejected nor counted, as
        ``SyncVectorEnv`` never passes them to its envs (the shapes and dtypes are still
        checked: they are those of the whole batch)."""
        task, nb = self.task, self.num_envs
        if self.view == "centralized":
            a = to_real_array(actions, "actions")
            shape: tuple[int, ...] = (nb, self._act_agent.size)
            if a.shape != shape:
                raise ValueError(f"actions must have shape {shape}, got {a.shape}")
            if available() and a.dtype in _UNPACKED:
                out = unpack_columns(np.ascontiguousarray(a), self._act_flat, task.n_agents)
            else:
                out = np.zeros((nb, task.n_agents, 3))
                out[:, self._act_agent, self._act_axis] = a
        else:
            out = np.zeros((nb, task.n_agents, 3))
            if not isinstance(actions, dict) or set(actions) != set(self.groups):
                # keys of any type are named in the message (sorted by their repr: keys of
                # mixed types do not compare)
                given = (f" with keys [{', '.join(sorted(map(repr, actions)))}]"
                         if isinstance(actions, dict) else "")
                raise ValueError(f"actions must be a dict with keys {sorted(self.groups)}, got "
                                 f"{type(actions).__name__}{given}")
            for k, idx in self.groups.items():
                a = to_real_array(actions[k], f"actions[{k!r}]")
                shape = (nb, *self.single_action_space[k].shape)  # type: ignore[index]
                if a.shape != shape:
                    raise ValueError(f"actions[{k!r}] must have shape {shape}, got {a.shape}")
                out[:, idx, : shape[2]] = a
        if ignored is not None:
            out[ignored] = 0.0
        out, clipped = self._check(out, batched=True)
        self._n_clipped += clipped
        return out

    def _infos(self, tr_reason: np.ndarray, summary: Summary,
               mask: np.ndarray | None = None) -> dict[str, Any]:
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else mask
        info = {"reason": tr_reason.astype(np.int64), "_reason": mask.copy(),
                "max_error": _max_abs(summary.err), "_max_error": mask.copy(),
                "n_clipped": self._n_clipped.copy(), "_n_clipped": mask.copy()}
        return info

    # -- VectorEnv API -------------------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[VecObs, dict[str, Any]]:
        """Reset every formation (``seed``: an int >= 0, formation b gets ``seed + b``, or a
        list of one seed or None per formation), or those of ``options["reset_mask"]`` (B,)
        bool. ``options`` is None or a dict; keys other than ``reset_mask`` are ignored.

        A reset by mask is Gymnasium's ``SyncVectorEnv``'s: only the masked formations take
        their seed (``seed + b`` or ``seed[b]``) and draw anything; the others keep their
        generators and their episodes, and the infos' ``"_key"`` masks are the reset mask."""
        if self.closed:
            raise closed_error("reset()")
        # reset_mask is the one option read (other keys are ignored)
        mask = checks.options_dict("options", options).get("reset_mask")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(f"options['reset_mask'] must be a bool array of shape "
                                 f"({self.num_envs},), got {mask.dtype} {mask.shape}")
        if self.episodes.batch is None:  # the first reset starts every formation
            mask = None
        self.episodes.seed(seed, mask)
        if mask is None:
            summary = self.episodes.reset()
            self._n_clipped[:] = 0
            self._prev_done[:] = False
        else:
            summary = self.episodes.reset(mask)
            self._n_clipped[mask] = 0
            self._prev_done[mask] = False
        codes = np.zeros(self.num_envs, dtype=np.int64)
        return self._obs(summary.obs), self._infos(codes, summary, mask)

    def step(self, actions: VecObs) -> tuple[VecObs, np.ndarray, np.ndarray, np.ndarray,
                                              dict[str, Any]]:
        ep = self.episodes
        if self.closed:
            raise closed_error("step()")
        if ep.batch is None:
            raise RuntimeError("step() called before reset(); call reset() first")
        mode = self.autoreset_mode
        resetting = self._prev_done if mode == AutoresetMode.NEXT_STEP else None
        if resetting is not None and not resetting.any():
            resetting = None
        a = self._actions(actions, ignored=resetting)
        if resetting is not None:
            ep.reset(resetting)
            self._n_clipped[resetting] = 0
            tr = ep.step(a, active=~resetting)
        else:
            tr = ep.step(a)
        done = tr.terminated | tr.truncated
        rewards = tr.rewards
        infos = self._infos(tr.reason, tr.summary)
        if self.view == "grouped":
            infos["agent_rewards"] = {k: rewards[:, idx].astype(np.float32)
                                      for k, idx in self.groups.items()}
            infos["_agent_rewards"] = np.ones(self.num_envs, dtype=bool)
        reward = mean_rows(rewards)
        # the step's observations are new arrays that the stepper never writes to again (a reset
        # writes into a copy): handed out as they are
        if mode == AutoresetMode.NEXT_STEP:
            self._prev_done = done.copy()
            obs = self._obs(tr.summary.obs, copy=False)
        elif mode == AutoresetMode.SAME_STEP and done.any():
            final: Any = self._obs(tr.summary.obs, copy=False)  # (an array or a dict: the view's)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for b in np.flatnonzero(done):
                final_obs[b] = (final[b] if self.view == "centralized"
                                else {k: v[b] for k, v in final.items()})
            infos["final_obs"], infos["_final_obs"] = final_obs, done.copy()
            infos["final_info"] = {k: v.copy() for k, v in infos.items()
                                   if not k.startswith("_") and k != "final_obs"}
            infos["final_info"].update({f"_{k}": done.copy() for k in list(infos["final_info"])})
            infos["_final_info"] = done.copy()
            reset = ep.reset(done)
            self._n_clipped[done] = 0
            obs = self._obs(reset.obs, copy=False)
        else:
            obs = self._obs(tr.summary.obs, copy=False)
        return obs, reward, tr.terminated.copy(), tr.truncated.copy(), infos

    def state(self) -> np.ndarray:
        """Global state of every formation, (B, 9N) float64."""
        if self.closed:
            raise closed_error("state()")
        if self.episodes.batch is None:
            raise RuntimeError("state() called before reset(); call reset() first")
        return self.task.state_vector(self.episodes.batch)

    def close_extras(self, **kwargs: Any) -> None:
        self.episodes.batch = None


def _max_abs(err: np.ndarray) -> np.ndarray:
    """max_k |e_k| per formation, (B,): ``np.abs(err).max(axis=1)`` (compiled when numba is
    there: numpy's reduction over rows of a few edges costs more than the rest of the infos)."""
    if available() and err.shape[1] > 0:
        return row_max_abs(np.ascontiguousarray(err))
    return np.abs(err).max(axis=1)


def make_vector_env(num_envs: int, scenario: str | Scenario = "paper_tetrahedron",
                    **kwargs: Any) -> FormationVectorEnv:
    """The Gymnasium vector env (what ``gymnasium.make_vec(..., "vector_entry_point")`` builds)."""
    return FormationVectorEnv(num_envs, scenario, **kwargs)


def __getattr__(name: str) -> Any:  # the SB3 adapter, imported only when asked for
    if name in ("FormationVecEnv", "make_vec_env"):
        from . import sb3

        return getattr(sb3, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

