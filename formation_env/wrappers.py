"""Parameter sharing with Stable-Baselines3: every agent of every game is one entry of a VecEnv.

SuperSuit's usual recipe (``pad_observations_v0`` -> ``pad_action_space_v0`` ->
``pettingzoo_env_to_vec_env_v1`` -> ``concat_vec_envs_v1(..., base_class="stable_baselines3")``)
trains one policy shared by all agents, but under Gymnasium 1.x it cannot be seeded:

- ``PPO(..., seed=0)`` calls ``VecEnv.seed(0)``; SuperSuit's ``SB3VecEnvWrapper`` forwards it to its
  ``ConcatVecEnv``, a ``gymnasium.vector.VectorEnv``, which lost ``seed()`` in Gymnasium 1.0:
  ``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``;
- ``SB3VecEnvWrapper.reset()`` calls ``ConcatVecEnv.reset()`` without a seed, so a seed would not
  reach the games anyway;
- ``concat_vec_envs_v1`` makes its copies by cloudpickling one env, so unseeded copies share one
  random state and play the *same* episodes;
- truncation (the time limit) is reported as a plain ``done`` without ``"TimeLimit.truncated"``,
  so SB3 does not bootstrap the value of truncated episodes.

:class:`SharedPolicyVecEnv` keeps SuperSuit's ``MarkovVectorEnv`` (one game as a vector of its
agents, reset automatically at the episode end), pads natively (:class:`PaddedParallelEnv`: the
same spaces and numbers as SuperSuit's padding at a fraction of its cost) and replaces the
concatenation: each game is built by its own call to ``env_fn``; ``seed(s)`` makes the next
``reset()`` seed game k with ``s + k`` (the SB3 convention); later episodes follow from each
game's own generator; infos carry ``"TimeLimit.truncated"`` and ``"terminal_observation"`` as SB3
expects.

For the formation envs themselves, :class:`formation_env.envs.vector.FormationVecEnv`
(``view="shared"``) steps all games as one batch and is faster still; this module is the path for
any PettingZoo ``ParallelEnv`` (wrapped or not) through SuperSuit's conventions.

Example
-------
>>> import formation_env
>>> from formation_env.wrappers import shared_policy_vec_env
>>> from stable_baselines3 import PPO
>>> venv = shared_policy_vec_env(lambda: formation_env.parallel_env("tetrahedron"), 2, seed=0)
>>> model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, seed=0)  # doctest: +SKIP
>>> model.learn(256)  # doctest: +SKIP

Needs the ``train`` extra (``pip install 'formation-env[train]'``: stable-baselines3, supersuit).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from .core import checks
from .envs.actions import to_real_array

try:
    import supersuit as ss
    from stable_baselines3.common.vec_env import VecEnv
    from supersuit.utils.action_transforms.homogenize_ops import homogenize_spaces
except ImportError as exc:  # pragma: no cover - depends on the install
    raise ImportError(
        "formation_env.wrappers needs stable-baselines3 and supersuit: "
        "pip install 'formation-env[train]'"
    ) from exc

if TYPE_CHECKING:
    import gymnasium
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
    from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

__all__ = ["PaddedParallelEnv", "SharedPolicyVecEnv", "shared_policy_vec_env"]


class PaddedParallelEnv(BaseParallelWrapper):
    """SuperSuit's ``pad_action_space_v0(pad_observations_v0(env))`` without its AEC round trip.

    Every agent gets the same observation space (observations zero-padded at the end to the
    largest size) and the same action space (each agent uses the first ``n_i`` entries of its
    action). The spaces are SuperSuit's own (``homogenize_spaces``) and the numbers are identical,
    but the wrapper stays a native ``ParallelEnv``: SuperSuit's lambda wrappers convert
    parallel -> AEC -> parallel twice, which costs several times the formation env's own step.
    Only 1-D ``Box`` spaces are supported.
    """

    def __init__(self, env: ParallelEnv) -> None:
        super().__init__(env)
        agents = list(env.possible_agents)
        obs = [env.observation_space(a) for a in agents]
        act = [env.action_space(a) for a in agents]
        for sp in obs + act:
            if not (hasattr(sp, "shape") and len(sp.shape) == 1 and hasattr(sp, "low")):
                raise ValueError(f"PaddedParallelEnv supports 1-D Box spaces only, got {sp}")
        self._obs_space: spaces.Box = homogenize_spaces(obs)
        self._act_space: spaces.Box = homogenize_spaces(act)
        self._obs_pad = {a: self._obs_space.shape[0] - sp.shape[0]
                         for a, sp in zip(agents, obs, strict=True)}
        self._act_dim = {a: sp.shape[0] for a, sp in zip(agents, act, strict=True)}

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    def _pad(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        dt = self._obs_space.dtype
        return {a: np.concatenate([np.asarray(o, dtype=dt), np.zeros(self._obs_pad[a], dt)])
                for a, o in obs.items()}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._pad(obs), infos

    def step(self, actions: dict[str, Any]) -> tuple[
            dict[str, np.ndarray], dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]:
        if isinstance(actions, dict):
            actions = {a: (np.asarray(x)[: self._act_dim[a]] if a in self._act_dim else x)
                       for a, x in actions.items()}
        obs, rew, term, trunc, infos = self.env.step(actions)
        return self._pad(obs), rew, term, trunc, infos


MAX_GAMES = 2**16
"""Most games of one :class:`SharedPolicyVecEnv` (each is a Python env of its own)."""


def _own_dim(par: ParallelEnv, agent: str) -> int:
    """The size of ``agent``'s own action in the game ``par`` (before padding)."""
    dims = getattr(par, "_act_dim", None)
    return dims[agent] if dims is not None else int(np.prod(par.action_space(agent).shape))


class SharedPolicyVecEnv(VecEnv):
    """All agents of ``num_vec_envs`` independent games as one SB3 ``VecEnv`` (parameter sharing).

    Entry ``k * n_agents + i`` is agent ``possible_agents[i]`` of game ``k``. Observations are
    zero-padded to the largest agent observation and actions cut to each agent's own size
    (:class:`PaddedParallelEnv`, the same spaces and numbers as SuperSuit's
    ``pad_observations_v0`` / ``pad_action_space_v0``), so a planar agent's padded action has one
    unused entry.

    Parameters
    ----------
    env_fn : callable
        Returns a fresh PettingZoo ``ParallelEnv`` (e.g. ``lambda: formation_env.parallel_env(...)``);
        called once per game, so the games share no state.
    num_vec_envs : int
        Number of games.
    seed : int, optional
        Seeds the first ``reset()`` (same as calling :meth:`seed` before it).
    pad : bool
        Wrap each game in :class:`PaddedParallelEnv` (SuperSuit's padding, computed natively);
        needed when agents have different observation or action sizes.

    Notes
    -----
    ``seed(s)`` seeds game k with ``s + k`` at the next ``reset()`` only; later episodes (automatic
    resets inside a rollout, or a ``reset()`` without a new seed) draw from each game's own
    generator, so a run is reproducible from its first seed. ``seed(None)`` draws a fresh seed from
    the operating system, never from NumPy's global generator.
    """

    def __init__(self, env_fn: Callable[[], ParallelEnv], num_vec_envs: int = 1,
                 seed: int | None = None, pad: bool = True) -> None:
        num_vec_envs = checks.integer("num_vec_envs", num_vec_envs, 1, MAX_GAMES)
        self.par_envs: list[ParallelEnv] = []
        self.games: list[Any] = []  # SuperSuit's MarkovVectorEnv, one per game
        for _ in range(num_vec_envs):
            par = env_fn()
            if pad:
                par = PaddedParallelEnv(par)
            self.par_envs.append(par)
            self.games.append(ss.pettingzoo_env_to_vec_env_v1(par))
        self.num_games = len(self.games)
        self.agents_per_game = self.games[0].num_envs
        self.possible_agents = list(self.par_envs[0].possible_agents)
        super().__init__(self.num_games * self.agents_per_game, self.games[0].observation_space,
                         self.games[0].action_space)
        self._game_seeds: list[int | None] = [None] * self.num_games
        self._actions: np.ndarray | None = None
        self.closed = False
        # what step_async checks, per entry: the size of its agent's own action (the padding
        # after it is cut off unread), and whether its game rejects (not clips) out-of-range ones
        self._own_dim = np.array([_own_dim(par, agent) for par in self.par_envs
                                  for agent in self.possible_agents])
        self._rejects = np.repeat([getattr(getattr(par.unwrapped, "config", None),
                                           "on_invalid_action", None) == "raise"
                                   for par in self.par_envs], self.agents_per_game)
        if seed is not None:
            self.seed(seed)

    # -- seeding and reset --------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed game k with ``seed + k`` at the next ``reset()``; returns each entry's seed."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        seed = checks.seed("seed", seed, self.num_games)
        self._game_seeds = [seed + k for k in range(self.num_games)]
        return [s for s in self._game_seeds for _ in range(self.agents_per_game)]

    def reset(self) -> np.ndarray:
        self._check_open("reset()")
        obs: list[np.ndarray] = []
        infos: list[dict[str, Any]] = []
        for k, game in enumerate(self.games):
            opts = self._options[k * self.agents_per_game] or None
            o, inf = game.reset(seed=self._game_seeds[k], options=opts)
            obs.append(o)
            infos.extend(inf)
        self._game_seeds = [None] * self.num_games
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = infos
        return np.concatenate(obs, axis=0)

    # -- stepping -----------------------------------------------------------------------------
    def step_async(self, actions: np.ndarray) -> None:
        """Check every game's actions before any game steps, so that a rejected step changes
        nothing: the shape (one row per entry), and finite values in each agent's own entries
        (the padding is cut off unread)."""
        self._actions = None
        self._check_open("step_async()")
        a = to_real_array(actions, "actions")
        shape = (self.num_envs, *self.action_space.shape)  # type: ignore[misc]  # (a Box)
        if a.shape != shape:
            raise ValueError(f"actions must have shape {shape} (one row per agent of every "
                             f"game), got {a.shape}")
        own = np.arange(a.shape[1]) < self._own_dim[:, None]
        bad, rule = own & ~np.isfinite(a), "be finite"
        if not bad.any():  # then the range, in the games that reject (not clip)
            bad, rule = own & self._rejects[:, None] & (np.abs(a) > 1.0), "lie in [-1, 1]"
        if bad.any():
            r = int(np.argwhere(bad)[0][0])
            k, i = divmod(r, self.agents_per_game)
            raise ValueError(f"game {k}, agent {self.possible_agents[i]!r}: action must {rule}, "
                             f"got {a[r, :self._own_dim[r]].tolist()}")
        self._actions = a

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        n = self.agents_per_game
        obs: list[np.ndarray] = []
        rews: list[np.ndarray] = []
        dones: list[np.ndarray] = []
        infos: list[dict[str, Any]] = []
        for k, game in enumerate(self.games):
            o, r, term, trunc, inf = game.step(self._actions[k * n:(k + 1) * n])
            term, trunc = np.asarray(term, dtype=bool), np.asarray(trunc, dtype=bool)
            for i in range(n):
                inf[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            obs.append(o)
            rews.append(np.asarray(r, dtype=np.float32))
            dones.append(term | trunc)
            infos.extend(inf)
        self._actions = None
        return (np.concatenate(obs, axis=0), np.concatenate(rews), np.concatenate(dones),
                infos)

    def close(self) -> None:
        for game in self.games:
            game.close()
        self.closed = True

    def _check_open(self, call: str) -> None:
        if self.closed:
            raise RuntimeError(f"{call} called after close(); build a new SharedPolicyVecEnv")

    # -- attribute access (per entry; the attribute of the entry's game, unwrapped) ------------
    def _get_indices(self, indices: VecEnvIndices) -> list[int]:
        return checks.indices(indices, self.num_envs)

    def _game_of(self, indices: VecEnvIndices) -> list[Any]:
        return [self.par_envs[i // self.agents_per_game].unwrapped
                for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(e, attr_name) for e in self._game_of(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for e in {id(e): e for e in self._game_of(indices)}.values():
            setattr(e, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        return [getattr(e, method_name)(*method_args, **method_kwargs)
                for e in self._game_of(indices)]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper[Any, Any, Any, Any]],
                       indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per game (``render_mode="rgb_array"`` in ``env_fn``)."""
        return [par.render() for par in self.par_envs]


def shared_policy_vec_env(env_fn: Callable[[], ParallelEnv], num_vec_envs: int = 1,
                          seed: int | None = None, pad: bool = True) -> SharedPolicyVecEnv:
    """A seedable SB3 ``VecEnv`` over every agent of ``num_vec_envs`` games of ``env_fn()``.

    The drop-in replacement of SuperSuit's ``concat_vec_envs_v1(pettingzoo_env_to_vec_env_v1(
    pad_action_space_v0(pad_observations_v0(env))), num_vec_envs, base_class="stable_baselines3")``
    whose ``seed()`` works, so that ``PPO(..., seed=s)`` runs and is reproducible. See
    :class:`SharedPolicyVecEnv`.
    """
    return SharedPolicyVecEnv(env_fn, num_vec_envs, seed=seed, pad=pad)
