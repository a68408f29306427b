"""Stable-Baselines3 adapter: :class:`FormationVecEnv`, an SB3 ``VecEnv`` on the batched stepper.

Needs the ``train`` extra (this module is the only one of the envs that imports SB3; it is
imported when the class is first used). Auto-reset in SB3's convention (the observation after a
done is the next episode's first, the last one is ``infos[i]["terminal_observation"]``),
``TimeLimit.truncated``, ``reason`` (int code into
:data:`~formation_env.envs.task.REASONS`) and ``n_clipped`` in the infos of a done,
``seed()``/``reset()`` seeding. Two views:

- ``view="centralized"``: one row per formation, observations and actions concatenated over
  agents exactly as :class:`~formation_env.envs.gym_env.FormationGymEnv` (row b equals a
  ``FormationGymEnv`` reset with seed ``seed + b``), reward = mean over agents;
- ``view="shared"``: one row per (formation, agent) for parameter sharing: a planar agent's
  velocity gets a zero z entry so that every agent's neighbour blocks start at column 3, rows are
  zero-padded to the longest observation, then (``agent_id=True``) a one-hot agent index
  follows; actions are padded to 3 (a planar agent's third entry is ignored); per-agent rewards.

No second physics: every step is one :meth:`BatchedEpisodes.step` on the whole batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from ..compiled.reduce import mean_rows
from ..core import checks
from .actions import ActionCheck, to_real_array
from .batched import BatchedEpisodes
from .task import EnvConfig, FormationTask, closed_error

if TYPE_CHECKING:
    import gymnasium
    from stable_baselines3.common.vec_env.base_vec_env import (
        VecEnvIndices,
        VecEnvObs,
        VecEnvStepReturn,
    )

    from ..core.params import Scenario
    from .layout import Block

VIEWS = ("centralized", "shared")


class FormationVecEnv(VecEnv):
    """B formations in one SB3 VecEnv (see the module docstring for the two views)."""

    closed = False  # set by close()

    def __init__(self, num_envs: int, scenario: str | Scenario = "paper_tetrahedron",
                 view: str = "centralized", agent_id: bool = True, seed: int | None = None,
                 **options: Any) -> None:
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
        agent_id = checks.flag("agent_id", agent_id)
        if options.pop("render_mode", None) is not None:
            raise ValueError("FormationVecEnv does not render; use a single env to render")
        self.task = task = FormationTask(EnvConfig.make(scenario, **options))
        self.episodes = BatchedEpisodes(task, num_envs)
        self.n_formations = self.episodes.num_envs
        self.view = view
        self.agent_id = agent_id
        n = task.n_agents
        # flat action index -> (agent, axis)
        self._act_agent = np.concatenate([np.full(int(k), i) for i, k in enumerate(task.n_free)])
        self._act_axis = np.concatenate([np.arange(int(k)) for k in task.n_free])
        if view == "centralized":
            obs_space = spaces.Box(-np.inf, np.inf, (task.obs_total,), np.float32)
            act_space = spaces.Box(-1.0, 1.0, (int(task.n_free.sum()),), np.float32)
            rows = self.n_formations
        else:
            # scatter map from the flat observation to the padded rows; a planar agent's
            # entries after its 2 velocity entries move one column right (v_z = 0)
            # (the velocity block's end and the sizes come from the declared layout)
            v_end = [cast("Block", task.layout.find(i, "v")).stop for i in range(n)]
            cols = [np.arange(int(d)) + (np.arange(int(d)) >= e) * (3 - int(nf))
                    for d, e, nf in zip(task.obs_dims, v_end, task.n_free, strict=True)]
            self._width = int(max(c.max() for c in cols)) + 1
            self._pad = self._width + (n if agent_id else 0)
            obs_space = spaces.Box(-np.inf, np.inf, (self._pad,), np.float32)
            act_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
            rows = self.n_formations * n
            self._obs_row = np.concatenate([np.full(int(d), i) for i, d in enumerate(task.obs_dims)])
            self._obs_col = np.concatenate(cols)
        self.render_mode = None
        super().__init__(rows, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self._check = ActionCheck(task.names, task.n_free, task.config.on_invalid_action)
        self._n_clipped = np.zeros(self.n_formations, dtype=np.int64)
        if seed is not None:
            self.seed(seed)

    # -- helpers -----------------------------------------------------------------------------
    def _to_rows(self, obs_flat: np.ndarray) -> np.ndarray:
        if self.view == "centralized":
            return obs_flat
        n = self.task.n_agents
        out = np.zeros((obs_flat.shape[0], n, self._pad), dtype=np.float32)
        out[:, self._obs_row, self._obs_col] = obs_flat
        if self.agent_id:
            out[:, np.arange(n), self._width + np.arange(n)] = 1.0
        return out.reshape(-1, self._pad)

    def _unpack_actions(self, actions: object) -> np.ndarray:
        a = to_real_array(actions, "actions").astype(np.float64, copy=False)
        nb, n = self.n_formations, self.task.n_agents
        if self.view == "centralized":
            if a.shape != (nb, self._act_agent.size):
                raise ValueError(f"actions must have shape {(nb, self._act_agent.size)}, "
                                 f"got {a.shape}")
            out = np.zeros((nb, n, 3))
            out[:, self._act_agent, self._act_axis] = a
        else:
            if a.shape != (nb * n, 3):
                raise ValueError(f"actions must have shape {(nb * n, 3)}, got {a.shape}")
            out = np.where(self.task.free_mask, a.reshape(nb, n, 3), 0.0)
        out, clipped = self._check(out, batched=True)
        self._n_clipped += clipped
        return out

    # -- VecEnv API --------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        seed = checks.seed("seed", seed, self.n_formations)
        self._seeds = [seed + b for b in range(self.n_formations)]
        return self._seeds

    def reset(self) -> VecEnvObs:
        if self.closed:
            raise closed_error("reset()")
        self.episodes.seed(self._seeds[: self.n_formations])
        self._reset_seeds()  # the next reset continues the generators
        self._reset_options()
        self._n_clipped[:] = 0
        return self._to_rows(self.episodes.reset().obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = None  # a rejected action leaves nothing for step_wait to step
        if self.closed:
            raise closed_error("step()")
        self._actions = self._unpack_actions(actions)

    def step_wait(self) -> VecEnvStepReturn:
        task, ep = self.task, self.episodes
        if self._actions is None:
            raise RuntimeError("step_wait() called without an accepted step_async(actions) "
                               "before it; call step(actions)")
        actions, self._actions = self._actions, None
        tr = ep.step(actions)
        done = tr.terminated | tr.truncated
        if self.view == "centralized":
            rew = mean_rows(tr.rewards).astype(np.float32)
            dones = done
        else:
            rew = tr.rewards.reshape(-1).astype(np.float32)
            dones = np.repeat(done, task.n_agents)
        rows_per = 1 if self.view == "centralized" else task.n_agents
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        idx = np.flatnonzero(done)
        if idx.size:
            terminal = self._to_rows(tr.summary.obs[idx])
            summary = ep.reset(done)
            for n_, b in enumerate(idx):
                for r in range(rows_per):
                    info = infos[b * rows_per + r]
                    info["terminal_observation"] = terminal[n_ * rows_per + r]
                    info["TimeLimit.truncated"] = bool(tr.truncated[b])
                    info["reason"] = int(tr.reason[b])
                    info["n_clipped"] = int(self._n_clipped[b])
            self._n_clipped[idx] = 0
        else:
            summary = tr.summary
        return self._to_rows(summary.obs), rew, dones, infos

    def close(self) -> None:
        """Release the batch; the env then neither steps nor resets. Closing twice is fine."""
        self.closed = True
        self.episodes.batch = None

    def _get_indices(self, indices: VecEnvIndices) -> list[int]:
        """The env indices of ``indices`` (None: all), each an int in [-num_envs, num_envs)."""
        return checks.indices(indices, self.num_envs)

    def _whole_batch(self, what: str, indices: VecEnvIndices) -> list[int]:
        """The indices, which must be every env: the batch is one object."""
        idx = self._get_indices(indices)
        if sorted(set(idx)) != list(range(self.num_envs)):
            raise ValueError(f"{what} acts on every env of this batched VecEnv at once; "
                             f"indices must be None (or all {self.num_envs} envs), got "
                             f"{indices!r}")
        return idx

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batch (one object: ``indices`` must cover every env). What
        the spaces and the layout were built from cannot be set (:data:`FIXED_ATTRS`)."""
        self._whole_batch(f"set_attr({attr_name!r})", indices)
        if attr_name in FIXED_ATTRS or str(attr_name).startswith("_"):
            raise ValueError(f"set_attr({attr_name!r}): fixed when the env is built (its spaces "
                             f"and layout depend on it); build a new FormationVecEnv instead"
                             f" (fixed: {', '.join(FIXED_ATTRS)} and private attributes)")
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """The batch's method, called once per index: it acts on the whole batch (one object),
        so use it for queries (e.g. ``state``); ``reset`` resets every formation."""
        return [getattr(self, method_name)(*method_args, **method_kwargs)
                for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper[Any, Any, Any, Any]],
                       indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def get_images(self) -> list[np.ndarray | None]:
        return [None] * self.num_envs

    # -- extras ------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """Global state of every formation, (B, 9N) float64."""
        if self.closed:
            raise closed_error("state()")
        if self.episodes.batch is None:
            raise RuntimeError("state() called before reset(); call reset() first")
        return self.task.state_vector(self.episodes.batch)


FIXED_ATTRS = ("task", "episodes", "n_formations", "num_envs", "view", "agent_id",
               "observation_space", "action_space")
"""Attributes of :class:`FormationVecEnv` that :meth:`~FormationVecEnv.set_attr` refuses."""


def make_vec_env(num_envs: int, scenario: str | Scenario = "paper_tetrahedron",
                 view: str = "centralized", seed: int | None = None,
                 **options: Any) -> FormationVecEnv:
    """A seeded :class:`FormationVecEnv` (``seed`` + b seeds formation b at the first reset)."""
    return FormationVecEnv(num_envs, scenario, view=view, seed=seed, **options)
