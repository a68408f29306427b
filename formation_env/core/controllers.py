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
    """A controller as the compiled integrator (:func:`formation_env.compiled.loop.integrate`)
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
        return u - grad_spring_energy(q, self.law_formation, self.ops), theta_dot

    def axis_terms(self, vb: np.ndarray, theta):  # pragma: no cover - abstract
        """Body-axis part of the force, and the estimate's derivative (or None)."""
        raise NotImplementedError

    def force(self, q, v, theta=None, yaw=None) -> np.ndarray:
        return self(q, v, theta, yaw)[0]

    def sampled(self, vb: np.ndarray, spring: np.ndarray, theta=None):
        """The sampled-data, distributed form: ``(u, theta_dot)`` (..., N, 3) in each agent's own
        frame from what the agent measures: its velocity ``vb`` in its frame and ``spring``, its
        spring force :math:`-\\nabla_{q_i} H_s` of :attr:`law_formation` computed from its
        neighbours' measured relative positions (:func:`spring_force_local`). Gravity acts along
        z, which every agent's frame shares, so the same law holds in every frame.

        ``theta_dot`` is the rate held over the control period: the env advances the estimate
        (or integral) state to ``theta + dt * theta_dot`` exactly."""
        axis, theta_dot = self.axis_terms(vb, theta)
        return self.gravity_compensation() + axis + spring, theta_dot

    def gravity_compensation(self) -> np.ndarray:
        """:math:`\\nabla P_i = m_i g_i`, shape (N, 3)."""
        return self.model.m[:, None] * self.model.g

    @property
    def law_formation(self) -> Formation:
        """The formation whose spring force :math:`-\\nabla_{q_i} H_s` enters this law (its
        ``K`` and ``ell``; the same edges and distances as ``formation``): the task's own
        here, another gain or exponent in the sampled-data designs. ``__call__`` and the
        env's sampled form (``spring`` of :meth:`sampled`) both use it."""
        return self.formation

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


# --- sampled-data designs ---------------------------------------------------------------------


def zoh_mode_matrix(dt: float, lam: float, kp: float, kd: float, ki: float = 0.0,
                    rho: float = 1.0, delay: int = 0, alpha: float = 0.0) -> np.ndarray:
    """Closed-loop matrix of one mode of the sampled-data loop, one control period long.

    The mode is :math:`\\ddot x = \\rho\\, a_k` with the acceleration command held over
    :math:`[t_k, t_k + dt)` (zero-order hold), from the error :math:`e = -\\lambda x`:

    .. math:: a_k = -\\lambda k_p x_k - k_d v_k + k_i s_k, \\qquad
        s_{k+1} = s_k + dt\\,(-\\lambda x_k - \\alpha v_k) ,

    exactly integrated: :math:`x_{k+1} = x_k + dt\\, v_k + \\tfrac{dt^2}{2}\\rho a_k`,
    :math:`v_{k+1} = v_k + dt\\,\\rho a_k`. ``lam`` (:math:`\\lambda`) is the mode's stiffness
    (an eigenvalue of the linearised spring map; 0 for a rigid motion of the formation), ``rho``
    the true / nominal mass ratio, ``delay`` 0 or 1 control period between the measurement of
    :math:`(x, v)` and the command, ``alpha`` (s) the velocity term of the integral
    (:class:`Pid`). The state is :math:`(x, v, s)` (with one period of delay also the held
    measurement: 5 states). A state that feeds nothing back is left out: :math:`s` with
    ``ki = 0`` (PD), and :math:`x` of a rigid motion (``lam = 0``: the formation may rest
    anywhere), so that their neutral pole 1 is not counted as the loop's.
    Gains per unit mass: ``kp`` in 1/s², ``kd`` in 1/s, ``ki`` in 1/s³.
    """
    a = _zoh_full_matrix(dt, lam, kp, kd, ki, rho, delay, alpha)
    drop = set()
    if ki == 0:
        drop.add(a.shape[0] - 1)
    if lam == 0:
        drop |= {0, 2} if delay else {0}
    keep = [k for k in range(a.shape[0]) if k not in drop]
    return a[np.ix_(keep, keep)]


def _zoh_full_matrix(dt, lam, kp, kd, ki, rho, delay, alpha=0.0) -> np.ndarray:
    step = np.array([[1.0, dt], [0.0, 1.0]])
    hold = np.array([0.5 * dt * dt, dt]) * rho
    if delay == 0:
        a = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [-dt * lam, -dt * alpha, 1.0]])
        a[:2] -= np.outer(hold, [lam * kp, kd, -ki])
    elif delay == 1:
        a = np.zeros((5, 5))  # x, v, x measured a period ago, v measured a period ago, s
        a[:2, :2] = step
        a[2, 0] = a[3, 1] = a[4, 4] = 1.0
        a[4, 2], a[4, 3] = -dt * lam, -dt * alpha
        a[:2, 2:] -= np.outer(hold, [lam * kp, kd, -ki])
    else:
        raise ValueError(f"zoh_mode_matrix: delay must be 0 or 1 control period, got {delay!r}")
    return a


def zoh_spectral_radius(dt: float, lams, kp: float, kd: float, ki: float = 0.0,
                        rhos=(1.0,), delays=(0,), alpha: float = 0.0) -> float:
    """The largest modulus of the discrete closed-loop poles (:func:`zoh_mode_matrix`) over the
    modes ``lams``, mass ratios ``rhos`` and delays ``delays``: < 1 is stability of the sampled
    linearisation, and ``-dt / log(radius)`` (s) the time constant of its slowest mode."""
    return max(float(np.max(np.abs(np.linalg.eigvals(
        zoh_mode_matrix(dt, lam, kp, kd, ki, r, d, alpha)))))
        for lam in np.atleast_1d(lams) for r in rhos for d in delays)


def zoh_pid_gains(dt: float, omega: float, omega_i: float) -> tuple[float, float, float]:
    """Gains per unit mass ``(kp, kd, ki)`` (1/s², 1/s, 1/s³) that place the poles of the unit
    mode (:math:`\\lambda = 1`, :func:`zoh_mode_matrix`) of the sampled-data loop at period ``dt``.

    The poles are the images :math:`z = e^{s\\, dt}` of a double pole :math:`s = -\\omega` and a
    pole :math:`s = -\\omega_i` (rad/s): the design is exact for the zero-order hold, not an
    emulation. The characteristic polynomial is affine in :math:`(k_p, k_d, k_i)`, so the gains
    solve a 3 x 3 linear system.
    """
    for nm, x in (("dt", dt), ("omega", omega), ("omega_i", omega_i)):
        if not (np.isfinite(x) and x > 0):
            raise ValueError(f"zoh_pid_gains: {nm} must be finite and > 0, got {x!r}")
    target = np.poly(np.exp(-dt * np.array([omega, omega, omega_i])))[1:]

    def coeffs(g):
        return np.real(np.poly(_zoh_full_matrix(dt, 1.0, *g, 1.0, 0, 0.0)))[1:]

    c0 = coeffs((0.0, 0.0, 0.0))
    jac = np.stack([coeffs(e) - c0 for e in np.eye(3)], axis=1)
    kp, kd, ki = np.linalg.solve(jac, target - c0)
    return float(kp), float(kd), float(ki)


def _held_rate(theta, step_value, dt, lo, hi):
    """The rate that, held over ``dt``, moves ``theta`` to ``clip(theta + dt * step_value, lo,
    hi)``: a discrete integration with a projection onto ``[lo, hi]`` (anti-windup)."""
    return (np.clip(theta + dt * step_value, lo, hi) - theta) / dt


def _check_positive_option(owner: str, name: str, value) -> float:
    x = value
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not (
            np.isfinite(x) and x > 0):
        raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")
    return float(x)


@register_controller
@dataclass(frozen=True, eq=False)
class Pid(Controller):
    """Distributed PID on the distance errors, designed for the zero-order hold at period ``dt``.

    Agent i, from its own velocity and its neighbours' relative positions :math:`r_{ij}`:

    .. math::
        e_i = \\sum_{j \\in \\mathcal N_i} (\\|r_{ij}\\| - d_{ij}) \\frac{r_{ij}}{\\|r_{ij}\\|},
        \\qquad u_i = \\hat m_i g_i + \\hat m_i (k_p e_i + k_i s_i - k_d v_i),

    :math:`e_i` is the spring force of the paper's :math:`H_s` with :math:`\\ell = 1` and unit
    gains (:attr:`~Controller.law_formation`): its stiffness along an edge is 1 N/m whatever the distance, so
    poles placed for the sampled linearisation hold over the whole workspace (the paper's
    :math:`\\ell = 2` stiffness grows with the squared distance). Gains scale with the nominal
    mass :math:`\\hat m_i`, so every agent has the same closed loop per unit mass and the
    linearised loop splits into modes :math:`\\ddot x = -\\lambda k_p x - k_d v + k_i s`,
    :math:`\\dot s = -\\lambda x - \\alpha v`, :math:`\\lambda` an eigenvalue of the unit
    rigidity Laplacian, 0 for a rigid motion (:func:`zoh_mode_matrix`). The integral
    :math:`s_i` (m s, free coordinates only) is carried in the estimate state ``theta``:
    sampled, :math:`s_{k+1} = \\mathrm{clip}(s_k + dt\\,(e_k - \\alpha v_k), \\pm s_{max})`
    (the held rate of :meth:`~Controller.sampled` integrates to exactly that), with the anti-windup bound
    :math:`s_{max} = a_{max} / k_i` so that the integral term never commands more than
    ``integral_limit`` per unit mass; in continuous time (``__call__``, privileged)
    :math:`\\dot s_i = e_i - \\alpha v_i` with conditional integration at the bound.

    The bandwidth is limited by the sensor noise :math:`\\sigma` (``obs_noise``): the noise
    reaches the positions through :math:`k_p` each period, and in the linearisation the
    position error it causes has a standard deviation :math:`\\propto \\sigma
    \\sqrt{k_p / k_d} \\propto \\sigma \\sqrt{\\omega}`. So the design pole is
    :math:`\\omega_d = \\omega \\min(1, (\\sigma_{ref} / \\sigma)^2)`, kept at least
    ``omega_min``: the full ``omega`` up to ``noise_ref``, and the same noise-induced error above
    it.

    Parameters
    ----------
    dt : float
        Control period the gains are designed for, s (the env passes its ``dt``).
    obs_noise : float
        Sensor noise std the gains are designed for, m and m/s (the env passes its
        ``obs_noise``).
    omega, omega_i : float
        Design poles, rad/s (:func:`zoh_pid_gains`): a double pole at :math:`-\\omega_d` and one
        at :math:`-\\omega_i` (default :math:`\\omega_d / 2`) for the unit mode, mapped to
        :math:`e^{s\\,dt}`.
    noise_ref, omega_min : float
        The noise rule above: :math:`\\sigma_{ref}` (m) and the smallest :math:`\\omega_d`
        (rad/s).
    alpha : float or None
        Velocity term of the integral, s: :math:`s_i` integrates :math:`e_i - \\alpha v_i`.
        An integral of relative errors alone cannot see a rigid motion of the formation (a
        translation, a turn about z), so whatever part of it drives one is never unwound, and
        the formation would drift or spin at rest shape; the velocity term stops those motions
        and vanishes at rest, so the equilibrium is still :math:`e_i = 0`. Default
        :math:`\\alpha = k_d / (4 k_i)`: the rigid motions' slow pole at
        :math:`k_i\\alpha/k_d = 0.25` s⁻¹ (0 without integral).
    gains : (kp, kd, ki) or None
        Gains per unit mass (1/s², 1/s, 1/s³) instead of the design; ``ki`` may be 0 (PD).
    integral_limit : float
        Anti-windup bound :math:`a_{max}` of the integral term, m/s² per unit mass (5: half of
        g, a nominal mass off by up to 50% under gravity).
    """

    dt: float = 0.05
    obs_noise: float = 0.0
    omega: float = 2.75
    omega_i: float | None = None
    noise_ref: float = 0.0067
    omega_min: float = 1.0
    gains: tuple[float, float, float] | None = None
    integral_limit: float = 5.0
    alpha: float | None = None

    adaptive = True  # the integral rides the estimate state
    name = "pid"
    env_options = ("dt", "obs_noise")

    def __post_init__(self) -> None:
        super().__post_init__()
        dt = _check_positive_option("Pid", "dt", self.dt)
        sigma = self.obs_noise
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float, np.integer,
                                                             np.floating)) or not (
                np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"Pid.obs_noise must be a finite number >= 0, got {sigma!r}")
        omega = _check_positive_option("Pid", "omega", self.omega)
        noise_ref = _check_positive_option("Pid", "noise_ref", self.noise_ref)
        omega_min = _check_positive_option("Pid", "omega_min", self.omega_min)
        if sigma > noise_ref:
            omega = max(omega_min, omega * (noise_ref / sigma) ** 2)
        omega_i = _check_positive_option("Pid", "omega_i",
                                         0.5 * omega if self.omega_i is None else self.omega_i)
        limit = _check_positive_option("Pid", "integral_limit", self.integral_limit)
        if self.gains is None:
            gains = zoh_pid_gains(dt, omega, omega_i)
        else:
            g = tuple(self.gains) if isinstance(self.gains, (tuple, list)) else ()
            ok = len(g) == 3 and all(
                not isinstance(x, bool) and isinstance(x, (int, float, np.integer, np.floating))
                and np.isfinite(x) for x in g)
            if not ok or g[0] <= 0 or g[1] <= 0 or g[2] < 0:
                raise ValueError(f"Pid.gains must be (kp, kd, ki) with kp, kd > 0 and ki >= 0, "
                                 f"got {self.gains!r}")
            gains = tuple(float(x) for x in g)
        for k, v in dict(dt=dt, obs_noise=float(sigma), omega_i=omega_i, integral_limit=limit,
                         gains=gains).items():
            object.__setattr__(self, k, v)
        f = self.formation
        object.__setattr__(self, "_law", Formation(f.edges, f.d, 1.0, ell=1))
        kp, kd, ki = gains
        m = self.model.m[:, None]
        object.__setattr__(self, "_kp", kp * m)
        object.__setattr__(self, "_kd", kd * m)
        object.__setattr__(self, "_ki", ki * m)
        object.__setattr__(self, "omega_d", omega)  # the design pole after the noise rule
        if self.alpha is None:
            alpha = 0.25 * kd / ki if ki > 0 else 0.0
        else:
            alpha = self.alpha
            if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.integer,
                                                                 np.floating)) or not (
                    np.isfinite(alpha) and alpha >= 0):
                raise ValueError(f"Pid.alpha must be a finite number >= 0, got {alpha!r}")
        object.__setattr__(self, "alpha", float(alpha))
        s_max = limit / ki if ki > 0 else 0.0
        # (N, 3) anti-windup bound of the integral, m s (0 on a planar agent's z)
        object.__setattr__(self, "s_max", s_max * self.model.free_mask)

    @property
    def law_formation(self) -> Formation:
        return self._law

    def _feedback(self, e, v, s):
        return self._kp * e + self._ki * s - self._kd * v

    def sampled(self, vb, spring, theta=None):
        s = np.zeros_like(vb) if theta is None else theta
        rate = _held_rate(s, spring - self.alpha * vb, self.dt, -self.s_max, self.s_max)
        return self.gravity_compensation() + self._feedback(spring, vb, s), rate

    def __call__(self, q, v, theta=None, yaw=None):
        # in each agent's body frame (yaw about z), as the sampled form in the env's local
        # frame: the integral is per body axis, like the adaptive estimate
        e = to_body(-grad_spring_energy(q, self._law, self.ops), yaw)
        vb = to_body(v, yaw)
        s = np.zeros(np.broadcast_shapes(q.shape, v.shape)) if theta is None else theta
        w = e - self.alpha * vb
        # conditional integration: frozen at the bound while the input pushes outwards
        held = (np.abs(s) >= self.s_max) & (s * w > 0)
        rate = np.where(held, 0.0, w) * self.model.free_mask
        u = to_body(self._feedback(e, vb, s), yaw, inverse=True)
        return self.gravity_compensation() + u, rate

    def compiled(self) -> CompiledForm | None:
        return None


@register_controller
@dataclass(frozen=True, eq=False)
class AdaptiveZoh(Adaptive):
    """The paper's adaptive law (eqs. (13)-(14)) as a sampled-data design for period ``dt``.

    .. math::
        u_i = \\nabla P_i + (\\mathrm{diag}(\\theta_i)\\xi_i(v_i) - \\hat m_i \\beta)\\, v_i
              - \\kappa \\nabla_{q_i} H_s, \\qquad
        \\theta_{k+1} = \\Pi\\big(\\theta_k - dt\\,\\gamma\\, \\xi(v_k)\\, v_k^2\\big),

    the force held over the period, :math:`\\Pi` the projection onto
    :math:`|\\theta_{ij}| \\le \\theta_{max,ij}`. Emulation with the gains chosen from ``dt``: the
    injected damping :math:`R_{di} = \\hat m_i \\beta` with :math:`\\beta\\,dt` = ``beta_dt``,
    and the paper's springs scaled by :math:`\\kappa = \\min(1, \\bar\\omega^2 dt^2 /
    (\\bar\\mu\\, dt^2))` with :math:`\\bar\\omega^2 dt^2` = ``stiff_dt2`` and :math:`\\bar\\mu`
    the Gershgorin bound :math:`\\max_i \\frac{2}{\\hat m_i} \\sum_{j} K_{ij}
    \\ell\\, d_{ij}^{2\\ell - 2}` on the stiffest mode of :math:`M^{-1}\\nabla^2 H_s` at the
    formation. A mode :math:`\\ddot x = -\\omega^2 x_k - \\beta v_k` under the hold is stable iff
    :math:`\\omega^2 dt / 2 < \\beta < 2 / dt` (Jury), so ``beta_dt`` < 2 and ``stiff_dt2`` <
    2 ``beta_dt`` bound every mode of the linearisation. The estimate (the plant's drag
    linearises to 0 at rest) and the projection keep the held cancellation term at most the
    nominal drag's size (``theta_max``, default the nominal :math:`c`).

    Parameters
    ----------
    dt : float
        Control period, s (the env passes its ``dt``).
    beta_dt : float
        :math:`\\beta\\, dt` (dimensionless, in (0, 2)).
    stiff_dt2 : float
        :math:`\\bar\\omega^2 dt^2` of the stiffest mode bound (dimensionless, > 0).
    theta_max : scalar, (N,), (N, 3) or None
        Projection bound of the estimate (the unit of ``c``); ``None``: the nominal ``c``.
    regressor, gamma, theta0
        As :class:`Adaptive`.
    """

    dt: float = 0.05
    beta_dt: float = 0.35
    stiff_dt2: float = 0.33
    theta_max: np.ndarray | float | None = None

    name = "adaptive-zoh"
    env_options = ("gamma", "dt")

    def __post_init__(self) -> None:
        super().__post_init__()
        dt = _check_positive_option("AdaptiveZoh", "dt", self.dt)
        beta_dt = _check_positive_option("AdaptiveZoh", "beta_dt", self.beta_dt)
        if beta_dt >= 2.0:
            raise ValueError(f"AdaptiveZoh.beta_dt must be < 2 (the hold's stability bound "
                             f"beta < 2 / dt), got {self.beta_dt!r}")
        stiff = _check_positive_option("AdaptiveZoh", "stiff_dt2", self.stiff_dt2)
        n = self.model.n_agents
        t_max = (self.model.c if self.theta_max is None
                 else _per_agent_vec3("AdaptiveZoh.theta_max", self.theta_max, n))
        if np.any(~np.isfinite(t_max)) or np.any(t_max < 0):
            raise ValueError(f"AdaptiveZoh.theta_max must be finite and >= 0, got "
                             f"{np.asarray(t_max).tolist()}")
        f, m = self.formation, self.model.m
        ell = f.ell
        per_edge = 2.0 * f.K * ell * f.d ** (2 * ell - 2)  # 2 x the stiffness along the edge
        load = np.zeros(n)
        np.add.at(load, f.edges[:, 0], per_edge)
        np.add.at(load, f.edges[:, 1], per_edge)
        mu_bar = float(np.max(load / m))
        kappa = min(1.0, stiff / (mu_bar * dt * dt))
        for k, v in dict(dt=dt, beta_dt=beta_dt, stiff_dt2=stiff, theta_max=np.asarray(
                t_max, dtype=np.float64)).items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "kappa", kappa)  # the spring scale of the design
        # the injected damping m_i beta (N, 3), kg/s
        object.__setattr__(self, "R_d", np.broadcast_to(m[:, None] * beta_dt / dt, (n, 3)).copy())
        object.__setattr__(self, "_law", Formation(f.edges, f.d, kappa * f.K, ell=ell))

    @property
    def law_formation(self) -> Formation:
        return self._law

    def _axis(self, vb, theta):
        if theta is None:
            theta = self.theta0
        xi = damping_regressor(vb, self.regressor)
        return (theta * xi - self.R_d) * vb, -self.gamma * xi * vb * vb, theta

    def axis_terms(self, vb, theta):
        axis, step_value, theta = self._axis(vb, theta)
        at_bound = ((theta >= self.theta_max) & (step_value > 0)) | (
            (theta <= -self.theta_max) & (step_value < 0))
        return axis, np.where(at_bound, 0.0, step_value)

    def sampled(self, vb, spring, theta=None):
        axis, step_value, theta = self._axis(vb, theta)
        rate = _held_rate(theta, step_value, self.dt, -self.theta_max, self.theta_max)
        return self.gravity_compensation() + axis + spring, rate

    def compiled(self) -> CompiledForm | None:
        return None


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
