"""The paper's controllers as distributed reference policies.

Every policy is built from an env or its task (``AdaptivePolicy(env)``) and computes each agent's action
**only from that agent's own observation** and its own known (nominal) parameters: its mass,
gravity, damping coefficients and desired damping, and the desired distances and gains of its
incident edges. That is what "distributed" means here. Forces are computed in the agent's frame
(the damping acts along body axes, gravity along z), so the policies work unchanged with
``frame="local"``.

The policies are for ``action_mode="force"`` (action = force / u_max, clipped to [-1, 1]); in
``"residual"`` mode the env already applies the reference controller and :class:`ZeroPolicy`
gives exactly that.

.. py:type:: EnvLike

   What a policy is built from (the type of its ``env`` argument): a
   :class:`~formation_env.envs.task.FormationTask`, an env of this package, or a Gymnasium env,
   wrapped or not, whose ``unwrapped`` has a ``task``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from .core.controllers import adaptive_local, gradient_local, ida_pbc_local
from .core.dynamics import damping_regressor

if TYPE_CHECKING:
    from typing import TypeAlias

    import gymnasium

    from .envs.layout import Block
    from .envs.parallel import FormationParallelEnv
    from .envs.task import FormationTask
    from .envs.vector import FormationVectorEnv

    EnvLike: TypeAlias = (FormationTask | FormationParallelEnv | FormationVectorEnv
                          | gymnasium.Env[Any, Any])  # (documented in the module docstring)


def _task_of(env: EnvLike) -> FormationTask:
    """The :class:`~formation_env.envs.task.FormationTask` of an env, a wrapped env or a task."""
    from .envs.task import FormationTask

    if isinstance(env, FormationTask):
        return env
    task: FormationTask | None = getattr(env, "task", None)
    if not task:
        unwrapped: Any = env.unwrapped
        task = unwrapped.task
    return task


class Policy:
    """Base class: ``reset()``, ``act(observations) -> actions`` and ``forces(observations)``."""

    needs_force_mode = True

    def __init__(self, env: EnvLike) -> None:
        task = _task_of(env)
        self.task = task
        cfg = task.config
        if self.needs_force_mode and cfg.action_mode != "force":
            raise ValueError(
                f"{type(self).__name__} drives action_mode='force'; this env has "
                f"action_mode={cfg.action_mode!r} (use ZeroPolicy there: a zero residual is the "
                "reference controller)"
            )
        a, f = task.agents, task.formation
        self.names = list(task.names)
        self.u_max = cfg.u_max
        self.dt = cfg.dt
        self.ell = f.ell
        self.n_free = [int(n) for n in task.n_free]
        # per agent: its edges' d and K in observation order
        self.d = [task.pair_d[task.pair_start[i]:task.pair_start[i + 1]] for i in range(a.n_agents)]
        self.K = [f.K[task.pair_edge[task.pair_start[i]:task.pair_start[i + 1]]]
                  for i in range(a.n_agents)]
        self.degree = [int(x) for x in task.degree]
        self.model = a
        # where each agent's blocks sit in its observation (task.layout)
        lay = task.layout
        self.v_at = [cast("Block", lay.find(i, "v")).offset for i in range(a.n_agents)]
        # (k_i, 3) entries of r_ij of each neighbour block, in neighbour order
        self.r_at = [np.array([[blk.offset + x for x in range(3)]
                               for blk in lay.neighbour_blocks(i)], dtype=np.int64).reshape(-1, 3)
                     for i in range(a.n_agents)]
        theta = [lay.find(i, "theta") for i in range(a.n_agents)]
        self.theta_at = [None if blk is None else blk.offset for blk in theta]
        self.reset()

    def reset(self) -> None:
        """Forget any internal state (call at every episode start)."""

    def _parse(self, i: int, obs_i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Own velocity (3, agent frame) and neighbours' relative positions (k_i, 3)."""
        o = np.asarray(obs_i, dtype=np.float64)
        nf, k = self.n_free[i], self.v_at[i]
        v = np.zeros(3)
        v[:nf] = o[k:k + nf]
        return v, o[self.r_at[i]]

    def force(self, i: int, obs_i: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        """Agent i's force (3, agent frame) from its own observation."""
        raise NotImplementedError

    def forces(self, observations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Every agent's force (3, agent frame) from its own observation."""
        return {name: self.force(i, observations[name]) for i, name in enumerate(self.names)}

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Actions in [-1, 1]: each agent's force / u_max (free coordinates), clipped."""
        out = {}
        for i, name in enumerate(self.names):
            u = self.force(i, observations[name])[: self.n_free[i]]
            out[name] = np.clip(u / self.u_max, -1.0, 1.0).astype(np.float32)
        return out

    __call__ = act


class ZeroPolicy(Policy):
    """All-zero actions: no force in ``"force"`` mode, the reference controller in ``"residual"``."""

    needs_force_mode = False

    def force(self, i: int, obs_i: np.ndarray) -> np.ndarray:
        return np.zeros(3)


class GradientPolicy(Policy):
    """Distance gradient with damping injection k_v = R_d (does not cancel the plant damping)."""

    def force(self, i: int, obs_i: np.ndarray) -> np.ndarray:
        v, r = self._parse(i, obs_i)
        a = self.model
        return gradient_local(v, r, self.d[i], self.K[i], self.ell, a.m[i], a.g[i], a.R_d[i])


class IdaPbcPolicy(Policy):
    """IDA-PBC with known (nominal) damping, paper eq. (5)."""

    def force(self, i: int, obs_i: np.ndarray) -> np.ndarray:
        v, r = self._parse(i, obs_i)
        a = self.model
        return ida_pbc_local(v, r, self.d[i], self.K[i], self.ell, a.m[i], a.g[i], a.c[i],
                             a.R_d[i], a.damping)


class AdaptivePolicy(Policy):
    """Adaptive IDA-PBC, paper eqs. (13)-(14), with a diagonal estimate per agent.

    If the observation carries the estimate (``obs_theta=True``) it is used, so the force equals
    the env's embedded adaptive controller at every step. Otherwise each agent integrates its own
    estimate over the control period from its own velocity (explicit Euler at ``dt``).
    """

    def __init__(self, env: EnvLike, gamma: float | None = None) -> None:
        task = _task_of(env)
        self.gamma = task.config.gamma if gamma is None else float(gamma)
        super().__init__(env)

    def reset(self) -> None:
        self.theta = np.zeros((len(self.names), 3))

    def force(self, i: int, obs_i: np.ndarray) -> np.ndarray:
        v, r = self._parse(i, obs_i)
        a = self.model
        k = self.theta_at[i]
        if k is not None:
            self.theta[i] = np.asarray(obs_i[k:k + 3], dtype=np.float64)
        u, _ = adaptive_local(v, r, self.d[i], self.K[i], self.ell, a.m[i], a.g[i],
                              self.theta[i], a.R_d[i], a.damping, self.gamma)
        return u

    def act(self, observations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        actions = super().act(observations)
        if self.theta_at[0] is None:
            for i, name in enumerate(self.names):
                v, _ = self._parse(i, observations[name])
                xi = damping_regressor(v, self.model.damping)
                self.theta[i] += self.dt * (-self.gamma * xi * v * v)
        return actions


POLICIES: dict[str, type[Policy]] = {"zero": ZeroPolicy, "gradient": GradientPolicy, "ida-pbc": IdaPbcPolicy,
            "adaptive": AdaptivePolicy}


def make_policy(name: str, env: EnvLike, **kwargs: Any) -> Policy:
    """A reference policy by name: zero, gradient, ida-pbc, adaptive."""
    if name not in POLICIES:
        raise ValueError(f"policy must be one of {sorted(POLICIES)}, got {name!r}")
    return POLICIES[name](env, **kwargs)
