"""Distributed formation controllers of the paper and the usual baselines.

Each controller exists twice:

- as a *global* callable object ``ctrl(q, v, theta) -> (u, theta_dot)`` on batch-first arrays
  ``(..., N, 3)`` of positions and measured velocities (what the integrators use), and
- as a *local* function of what agent i knows: its own velocity :math:`v_i`, its own parameters
  and, for each neighbour j, the relative position :math:`r_{ij} = q_j - q_i` with the edge's
  :math:`d_k, K_k` (what the policies use).

Note :math:`B_{ik} z_k = q_i - q_j = -r_{ij}` whatever the orientation of edge k, so

.. math:: \\nabla_{q_i} H_s = -\\sum_{j \\in \\mathcal N_i} K_{ij}
    (\\|r_{ij}\\|^\\ell - d_{ij}^\\ell) \\|r_{ij}\\|^{\\ell-2} r_{ij}.

The controllers output a 3-vector per agent, as eq. (5) does; on a planar agent the z-component
only changes the constraint force :math:`\\lambda_i`, never the motion.

Every controller is one :class:`Controller` subclass registered with :func:`register_controller`
into :data:`CONTROLLERS`: it carries its ``name``, its parameters (dataclass fields, and in
``env_options`` the env options passed to them), its numpy form (:meth:`Controller.axis_terms` or
``__call__``) and, optionally, its compiled form (:meth:`Controller.compiled`, a
:class:`CompiledForm`); without one it runs on the numpy path only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np

from .dynamics import EdgeOps, damping_regressor, grad_spring_energy, to_body
from .params import DAMPING_MODELS, AgentParams, Formation, _per_agent_vec3

CONTROLLERS: dict[str, type[Controller]] = {}
"""The registered controllers, name -> class, in registration order (filled by
:func:`register_controller`): what :func:`make_controller`, the env's ``reference`` option and the
CLI's ``--controller`` accept."""


def register_controller(cls: type[Controller]) -> type[Controller]:
    """Class decorator: register a :class:`Controller` subclass under its ``name``.

    That is all a new controller needs: the env (``reference=<name>``, numpy path when it has no
    :meth:`~Controller.compiled` form), :func:`make_controller`, :func:`~formation_env.core.simulate`
    and the CLI pick it up from :data:`CONTROLLERS`.
    """
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise TypeError(f"register_controller takes a Controller subclass, got {cls!r}")
    name = cls.__dict__.get("name")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{cls.__name__} must set a class attribute name (a non-empty str) to "
                         "be registered")
    if CONTROLLERS.get(name, cls) is not cls:
        raise ValueError(f"controller name {name!r} is already registered by "
                         f"{CONTROLLERS[name].__name__}")
    CONTROLLERS[name] = cls
    return cls


class CompiledForm(NamedTuple):
    """A controller as the compiled integrator (:func:`formation_env.core.kernels.integrate`)
    evaluates it.

    ``kind`` selects the law, with :math:`\\xi` the regressor of damping model ``regressor``
    (``None``: the model's own) and every term along the agent's body axes:

    - 0: no feedback at all, :math:`u = 0`;
    - 1: :math:`(c_i \\xi(v_i) - R_{di}) v_i` (IDA-PBC, damping cancelled and injected);
    - 2: :math:`(\\theta_i \\xi(v_i) - R_{di}) v_i`,
      :math:`\\dot\\theta_i = -\\gamma_i \\xi(v_i) v_i^2` (adaptive; ``gamma`` (N, 3));
    - 3: :math:`-k_{v,i} v_i` (damping injection; ``k_v`` (N, 3), ``None``: :math:`R_{di}`);

    kinds 1-3 add the gravity compensation and the spring force of the controller's model and
    formation.
    """

    kind: int
    regressor: str | None = None
    gamma: np.ndarray | None = None
    k_v: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Controller:
    """Base class. ``model`` holds the parameters the controller *believes* (nominal values)."""

    formation: Formation
    model: AgentParams
    ops: EdgeOps = field(init=False, repr=False)

    name: ClassVar[str] = "controller"
    """Registry name (:func:`register_controller`)."""
    adaptive: ClassVar[bool] = False
    """Whether the controller integrates an estimate ``theta``."""
    env_options: ClassVar[tuple[str, ...]] = ()
    """Env options (:class:`~formation_env.envs.task.EnvConfig` fields) the env passes to the
    constructor, by the same name, when this controller is the ``reference``."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "ops", EdgeOps(self.formation.edges, self.model.n_agents))

    def __call__(self, q: np.ndarray, v: np.ndarray, theta: np.ndarray | None = None, yaw=None):
        """Return ``(u, theta_dot)`` from positions ``q`` and velocities ``v`` (..., N, 3).

        ``theta_dot`` is ``None`` for non-adaptive controllers. Velocities are measured, so a
        wrong nominal mass only enters through the gravity compensation. The axis-wise terms
        (damping cancellation and injection, the estimate) act along each agent's body axes,
        turned by ``yaw`` (..., N) about z (``None``: world axes).
        """
        vb = to_body(v, yaw)
        axis, theta_dot = self.axis_terms(vb, theta)
        u = self.gravity_compensation() + to_body(axis, yaw, inverse=True)
        return u - grad_spring_energy(q, self.formation, self.ops), theta_dot

    def axis_terms(self, vb: np.ndarray, theta):  # pragma: no cover - abstract
        """Body-axis part of the force, and the estimate's derivative (or None)."""
        raise NotImplementedError

    def force(self, q, v, theta=None, yaw=None) -> np.ndarray:
        return self(q, v, theta, yaw)[0]

    def sampled(self, vb: np.ndarray, spring: np.ndarray, theta=None):
        """The sampled-data, distributed form: ``(u, theta_dot)`` (..., N, 3) in each agent's own
        frame from what the agent measures: its velocity ``vb`` in its frame and ``spring``, its
        spring force :math:`-\\nabla_{q_i} H_s` computed from its neighbours' measured relative
        positions (:func:`spring_force_local`). Gravity acts along z, which every agent's frame
        shares, so the same law holds in every frame."""
        axis, theta_dot = self.axis_terms(vb, theta)
        return self.gravity_compensation() + axis + spring, theta_dot

    def gravity_compensation(self) -> np.ndarray:
        """:math:`\\nabla P_i = m_i g_i`, shape (N, 3)."""
        return self.model.m[:, None] * self.model.g

    def compiled(self) -> CompiledForm | None:
        """This controller's form in the compiled integrator, or ``None`` when it has none (it
        then runs on the numpy path only)."""
        return None


@register_controller
@dataclass(frozen=True, eq=False)
class IdaPbc(Controller):
    """IDA-PBC with known damping (paper eq. (5)).

    .. math:: u_i = \\nabla P_i + (R_i(v_i) - R_{di}) v_i - \\nabla_{q_i} H_s
    """

    name = "ida-pbc"

    def axis_terms(self, vb, theta):
        m = self.model
        return (m.c * damping_regressor(vb, m.damping) - m.R_d) * vb, None

    def compiled(self) -> CompiledForm:
        return CompiledForm(kind=1)


@register_controller
@dataclass(frozen=True, eq=False)
class Adaptive(Controller):
    """Adaptive IDA-PBC (paper eqs. (13)-(14)) with a diagonal estimate :math:`\\theta_i \\in \\mathbb{R}^3`.

    .. math::
        u_i = \\nabla P_i + (\\mathrm{diag}(\\theta_i)\\xi_i(v_i) - R_{di}) v_i - \\nabla_{q_i} H_s,
        \\qquad \\dot\\theta_{ij} = -\\gamma_{ij}\\, \\xi_{ij}(v_i)\\, v_{ij}^2 .

    Parameters
    ----------
    regressor : str
        Damping model whose regressor :math:`\\xi` is used (default: the model's own).
    gamma : scalar, (N,) or (N, 3)
        Adaptation gains :math:`\\Gamma_R` (diagonal), > 0. The paper uses 1.
    theta0 : scalar, (N,) or (N, 3)
        Initial estimate :math:`\\Theta_R(0)`; the paper uses 0.
    """

    regressor: str | None = None
    gamma: np.ndarray | float = 1.0
    theta0: np.ndarray | float = 0.0

    adaptive = True
    name = "adaptive"
    env_options = ("gamma",)

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.model.n_agents
        reg = self.model.damping if self.regressor is None else self.regressor
        if reg not in DAMPING_MODELS:
            raise ValueError(f"Adaptive.regressor must be one of {DAMPING_MODELS}, got {reg!r}")
        gamma = _per_agent_vec3("Adaptive.gamma", self.gamma, n)
        if np.any(~np.isfinite(gamma)) or np.any(gamma <= 0):
            raise ValueError(f"Adaptive.gamma must be finite and > 0, got {gamma.tolist()}")
        theta0 = _per_agent_vec3("Adaptive.theta0", self.theta0, n)
        object.__setattr__(self, "regressor", reg)
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "theta0", theta0)

    def axis_terms(self, vb, theta):
        if theta is None:
            theta = self.theta0
        xi = damping_regressor(vb, self.regressor)
        return (theta * xi - self.model.R_d) * vb, -self.gamma * xi * vb * vb

    def compiled(self) -> CompiledForm:
        return CompiledForm(kind=2, regressor=self.regressor, gamma=self.gamma)


@register_controller
@dataclass(frozen=True, eq=False)
class Gradient(Controller):
    """Distance-gradient law with damping injection, the usual non-pH baseline.

    .. math:: u_i = \\nabla P_i - k_{v,i} v_i - \\nabla_{q_i} H_s

    ``k_v`` (scalar, (N,) or (N, 3), > 0) defaults to :math:`R_{di}`. The plant's own damping is
    not cancelled.
    """

    k_v: np.ndarray | float | None = None
    name = "gradient"

    def __post_init__(self) -> None:
        super().__post_init__()
        k_v = self.model.R_d if self.k_v is None else _per_agent_vec3(
            "Gradient.k_v", self.k_v, self.model.n_agents
        )
        if np.any(~np.isfinite(k_v)) or np.any(k_v <= 0):
            raise ValueError(f"Gradient.k_v must be finite and > 0, got {np.asarray(k_v).tolist()}")
        object.__setattr__(self, "k_v", np.asarray(k_v, dtype=np.float64))

    def axis_terms(self, vb, theta):
        return -self.k_v * vb, None

    def compiled(self) -> CompiledForm:
        return CompiledForm(kind=3, k_v=self.k_v)


@register_controller
@dataclass(frozen=True, eq=False)
class ZeroController(Controller):
    """:math:`u = 0`."""

    name = "zero"

    def __call__(self, q, v, theta=None, yaw=None):
        return np.zeros(np.broadcast_shapes(q.shape, v.shape)), None

    def sampled(self, vb, spring, theta=None):
        return np.zeros_like(vb), None

    def compiled(self) -> CompiledForm:
        return CompiledForm(kind=0)


def make_controller(name: str, formation: Formation, model: AgentParams, **kwargs) -> Controller:
    """Build a controller by name: one of :data:`CONTROLLERS`."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {tuple(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name](formation, model, **kwargs)


# --- local (per-agent) forms ------------------------------------------------------------------


def spring_force_local(r: np.ndarray, d: np.ndarray, K: np.ndarray, ell: int) -> np.ndarray:
    """:math:`-\\nabla_{q_i} H_s` from the neighbours' relative positions ``r`` (k_i, 3)."""
    r = np.asarray(r, dtype=np.float64)
    n2 = np.sum(r * r, axis=-1)
    if ell == 2:
        coef = K * (n2 - d * d)
    else:
        nr = np.sqrt(n2)
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = K * (nr**ell - d**ell) * nr ** (ell - 2)
        coef = np.where(n2 > 0, coef, 0.0)  # ell = 1 at a coincident neighbour: no direction
    return np.sum(coef[..., None] * r, axis=-2)


def ida_pbc_local(v_i, r, d, K, ell, m_i, g_i, c_i, R_d_i, damping) -> np.ndarray:
    """Agent i's IDA-PBC force from its own velocity and its neighbours' relative positions."""
    v_i = np.asarray(v_i, dtype=np.float64)
    R_v = c_i * damping_regressor(v_i, damping)
    return m_i * np.asarray(g_i) + (R_v - R_d_i) * v_i + spring_force_local(r, d, K, ell)


def adaptive_local(v_i, r, d, K, ell, m_i, g_i, theta_i, R_d_i, regressor, gamma_i):
    """Agent i's adaptive force and estimate derivative ``(u_i, theta_dot_i)``."""
    v_i = np.asarray(v_i, dtype=np.float64)
    xi = damping_regressor(v_i, regressor)
    u = m_i * np.asarray(g_i) + (theta_i * xi - R_d_i) * v_i + spring_force_local(r, d, K, ell)
    return u, -gamma_i * xi * v_i * v_i


def gradient_local(v_i, r, d, K, ell, m_i, g_i, k_v_i) -> np.ndarray:
    """Agent i's distance-gradient force with damping injection."""
    v_i = np.asarray(v_i, dtype=np.float64)
    return m_i * np.asarray(g_i) - k_v_i * v_i + spring_force_local(r, d, K, ell)
