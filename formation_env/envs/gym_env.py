"""Centralized single-agent Gymnasium view of the formation problem (for SB3 and friends)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..core import checks
from .actions import to_real_array
from .parallel import FormationParallelEnv

if TYPE_CHECKING:
    from ..core.params import Scenario
    from .parallel import AgentInfos, AgentObs


class FormationGymEnv(gym.Env[np.ndarray, np.ndarray]):
    """All agents' observations and actions concatenated, in agent order; team reward.

    The observation is ``concat(obs[a] for a in agents)`` and the action
    ``concat(action[a] for a in agents)`` (2 entries per planar agent, 3 per free agent), so
    ``obs_slices``/``action_slices`` give each agent's part. The reward is the mean of the
    per-agent rewards (the team reward when ``local_ratio = 0``). Options, dynamics, episode end
    and info are those of :class:`~formation_env.envs.parallel.FormationParallelEnv`; ``info``
    holds the shared energies, ``reason`` (int code into :data:`~formation_env.envs.task.REASONS`),
    and per-agent arrays ``edge_errors`` (E,),
    ``lambda`` (N,), ``theta``, ``u_ref``, ``u`` (N, 3).

    ## Version History
    - v3 (residual ids only): the residual's base is the sampled-data PID on the agents' own
      observations (see :class:`~formation_env.envs.parallel.FormationParallelEnv`).
    - infos (all versions): ``info["reason"]`` is the integer code (was the name).
    - v2: each task's own RK4 substeps (see :class:`~formation_env.envs.parallel.FormationParallelEnv`).
    - v1: bounded reward (see :class:`~formation_env.envs.parallel.FormationParallelEnv`).
    - v0: initial release.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 20}

    def __init__(self, scenario: str | Scenario = "paper_tetrahedron",
                 render_mode: str | None = None, **options: Any) -> None:
        self.par = FormationParallelEnv(scenario, render_mode=render_mode, **options)
        self.task = self.par.task
        self.render_mode = render_mode
        self.agent_names = list(self.par.possible_agents)
        obs_dims = [self.par.observation_space(a).shape[0] for a in self.agent_names]
        act_dims = [self.par.action_space(a).shape[0] for a in self.agent_names]
        self.obs_slices = _slices(obs_dims)
        self.action_slices = _slices(act_dims)
        self.observation_space = spaces.Box(-np.inf, np.inf, (sum(obs_dims),), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (sum(act_dims),), np.float32)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        self.par._check_open("reset()")
        seed = None if seed is None else checks.seed("seed", seed)  # numpy ints too
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        obs, infos = self.par.reset(seed=seed, options=options)
        return self._flat_obs(obs), self._info(infos)

    def step(self, action: object) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = to_real_array(action, "action")
        if a.shape != self.action_space.shape:
            raise ValueError(
                f"action must have shape {self.action_space.shape} (concatenated per-agent "
                f"actions of {self.agent_names}), got shape {a.shape}"
            )
        actions = {ag: a[sl] for ag, sl in zip(self.agent_names, self.action_slices, strict=True)}
        obs, rew, term, trunc, infos = self.par.step(actions)
        reward = float(np.mean([rew[ag] for ag in self.agent_names]))
        ag0 = self.agent_names[0]
        return self._flat_obs(obs), reward, term[ag0], trunc[ag0], self._info(infos)

    def _flat_obs(self, obs: AgentObs) -> np.ndarray:
        return np.concatenate([obs[ag] for ag in self.agent_names]).astype(np.float32)

    def _info(self, infos: AgentInfos) -> dict[str, Any]:
        first = infos[self.agent_names[0]]
        out = {k: v for k, v in first.items()
               if k in ("V", "H", "dissipated", "damping_work", "effort", "reason")}
        out["edge_errors"] = self.par._summary.err[0].copy()  # type: ignore[union-attr]
        for key in ("lambda", "theta", "u_ref", "u"):
            out[key] = np.array([infos[ag][key] for ag in self.agent_names])
        return out

    def state(self) -> np.ndarray:
        return self.par.state()

    def render(self) -> np.ndarray | None:
        return self.par.render()

    def close(self) -> None:
        self.par.close()


def _slices(dims: Sequence[int]) -> list[slice]:
    ends = np.cumsum(dims)
    return [slice(int(e - d), int(e)) for d, e in zip(dims, ends, strict=True)]
