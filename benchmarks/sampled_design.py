"""How the gains of the sampled-data controllers (``pid``, ``adaptive-zoh``) were chosen.

    python benchmarks/sampled_design.py [--tasks ...] [--seeds 50] [--seed-start 5000]

Two parts, both on what the design may use (never the held-out seeds, 10000 and up):

1. **The sampled linearisation.** Each design's discrete closed-loop poles over the modes of the
   task's formation at its target shape (:func:`formation_modes`), the true / nominal mass ratios
   0.8, 1, 1.25 and 0 or 1 control period of observation delay
   (:func:`formation_env.core.controllers.zoh_spectral_radius`): the worst pole modulus (< 1 is
   stability) and the slowest mode's time constant ``-dt / log(radius)``.
2. **A sweep on validation seeds** (5000 and up, the validation seeds of the trainers): every
   design as ``reference_input="measured"`` with a zero residual on each task, its success rate
   at 1 mm and 1 cm, the mean and worst final max distance error and the 2% settling time.

The designs are the default of each controller and a small grid around it, and the
``adaptive-zoh`` law with integral action in place of its adaptation (:func:`integral_variant`),
registered under their own names for the run only.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from formation_env.core.controllers import (
    CONTROLLERS,
    AdaptiveZoh,
    Pid,
    _held_rate,
    register_controller,
    zoh_spectral_radius,
)
from formation_env.core.dynamics import damping_regressor
from formation_env.core.graph import rigidity_matrix
from formation_env.evaluation import Runner, rollout
from formation_env.task_registry import get_task

RHOS = (0.8, 1.0, 1.25)
"""True / nominal mass ratios of the linearisation check (the tasks draw x U(0.8, 1.2) at most)."""


def formation_modes(task: str) -> tuple[np.ndarray, np.ndarray]:
    """The nonzero eigenvalues at the task's target shape of the unit rigidity Laplacian
    :math:`R_u^\\top R_u` (the PID's modes, 1/m² x m²: dimensionless) and of
    :math:`M^{-1/2}\\nabla^2 H_s M^{-1/2}` (the paper's springs with the nominal masses, 1/s²)."""
    sc = get_task(task).make_scenario()
    a, f = sc.agents, sc.formation
    q = sc.q_star
    rig = rigidity_matrix(q, f.edges, a.planar)
    z = q[f.edges[:, 0]] - q[f.edges[:, 1]]
    nz = np.linalg.norm(z, axis=1)
    unit = rig / nz[:, None]
    stiff = f.K * f.ell * nz ** (2 * f.ell - 4)  # the paper's spring along each edge, / |z|^2
    m = np.repeat(a.m, 3)[a.free_mask.ravel()] ** -0.5
    lap = np.linalg.eigvalsh(unit.T @ unit)
    hess = np.linalg.eigvalsh((m[:, None] * (rig.T * stiff) @ rig) * m[None, :])
    tol = 1e-9
    return lap[lap > tol * lap.max()], hess[hess > tol * hess.max()]


def pid_variant(omega: float, ratio: float) -> str:
    """Register a :class:`Pid` with design poles ``omega`` and ``omega_i = ratio * omega``
    whatever the sensor noise (its noise rule off)."""
    name = f"pid[w={omega:g},wi/w={ratio:g}]"
    w, wi = omega, ratio * omega
    if name not in CONTROLLERS:
        @dataclass(frozen=True, eq=False)
        class Variant(Pid):
            omega: float = w
            omega_i: float | None = wi
            noise_ref: float = 1e6

        Variant.name = name
        register_controller(Variant)
    return name


def adaptive_variant(beta_dt: float, stiff_dt2: float) -> str:
    """Register an :class:`AdaptiveZoh` with the given ``beta_dt`` and ``stiff_dt2``."""
    name = f"adaptive-zoh[bdt={beta_dt:g},w2dt2={stiff_dt2:g}]"
    bdt, w2dt2 = beta_dt, stiff_dt2
    if name not in CONTROLLERS:
        @dataclass(frozen=True, eq=False)
        class Variant(AdaptiveZoh):
            beta_dt: float = bdt
            stiff_dt2: float = w2dt2

        Variant.name = name
        register_controller(Variant)
    return name


def integral_variant(ki: float, accel_limit: float = 5.0) -> str:
    """Register an :class:`AdaptiveZoh` with integral action instead of adaptation: the state
    carries :math:`s_i`, the clamped discrete integral of the spring acceleration
    :math:`-\\kappa\\nabla_{q_i}H_s / \\hat m_i` (m/s), the force gains
    :math:`\\hat m_i k_i s_i` (``ki`` in 1/s, at most ``accel_limit`` m/s² per kg), and the
    damping estimate stays at ``theta0`` (one 3-vector of state per agent holds one of the two).
    """
    name = f"adaptive-zoh+I[ki={ki:g}]"
    k_i, a_max = ki, accel_limit
    if name not in CONTROLLERS:
        @dataclass(frozen=True, eq=False)
        class Variant(AdaptiveZoh):
            def sampled(self, vb, spring, theta=None):
                s = np.zeros_like(vb) if theta is None else theta
                m = self.model.m[:, None]
                axis = (self.theta0 * damping_regressor(vb, self.regressor) - self.R_d) * vb
                s_max = a_max / k_i * self.model.free_mask
                rate = _held_rate(s, spring / m, self.dt, -s_max, s_max)
                return self.gravity_compensation() + axis + spring + m * k_i * s, rate

        Variant.name = name
        register_controller(Variant)
    return name


def linearisation_rows(task: str, dt: float) -> list[str]:
    lap, hess = formation_modes(task)
    sc = get_task(task).make_scenario()
    rows = [f"modes of `{task}`: unit Laplacian {np.round(lap, 3).tolist()}, "
            f"M^-1 Hess H_s {np.round(hess, 1).tolist()} 1/s²", "",
            "| design | kp, kd, ki (per kg), alpha (s) | radius, no delay | radius, 1 period delay | "
            "slowest τ (s) |",
            "|---|---|---|---|---|"]
    for omega in (1.0, 1.25, 1.5, 2.0, 2.75, 3.5):
        for ratio in (0.25, 0.5, 1.0):
            ctrl = Pid(sc.formation, sc.agents, dt=dt, omega=omega, omega_i=ratio * omega)
            r0 = zoh_spectral_radius(dt, lap, *ctrl.gains, rhos=RHOS, alpha=ctrl.alpha)
            r1 = zoh_spectral_radius(dt, lap, *ctrl.gains, rhos=RHOS, delays=(1,),
                                     alpha=ctrl.alpha)
            # the rigid motions (lam = 0), which only the integral's velocity term stops
            rr = zoh_spectral_radius(dt, [0.0], *ctrl.gains, rhos=RHOS, delays=(0, 1),
                                     alpha=ctrl.alpha)
            tau = -dt / np.log(max(r0, r1)) if max(r0, r1) < 1 else float("inf")
            rows.append(f"| pid ω={omega:g}, ω_i={ratio * omega:g} | "
                        f"{', '.join(f'{g:.2f}' for g in ctrl.gains)}, {ctrl.alpha:.3f} | "
                        f"{r0:.4f} | {r1:.4f} | {tau:.2f} (rigid motions: {rr:.4f}, "
                        f"{-dt / np.log(rr):.2f}) |")
    for beta_dt in (0.25, 0.35, 0.5):
        for stiff in (0.2, 0.33, 0.5):
            ctrl = AdaptiveZoh(sc.formation, sc.agents, dt=dt, beta_dt=beta_dt, stiff_dt2=stiff)
            beta = beta_dt / dt
            # a mode of the paper's springs scaled by kappa: x'' = -kappa mu x - beta v, so
            # kp = kappa mu / lam with lam = 1 in zoh_mode_matrix
            modes = ctrl.kappa * hess
            r0 = zoh_spectral_radius(dt, modes, 1.0, beta, rhos=RHOS)
            r1 = zoh_spectral_radius(dt, modes, 1.0, beta, rhos=RHOS, delays=(1,))
            tau = -dt / np.log(max(r0, r1)) if max(r0, r1) < 1 else float("inf")
            rows.append(f"| adaptive-zoh βdt={beta_dt:g}, ω̄²dt²={stiff:g} (κ={ctrl.kappa:.3f}) | "
                        f"κ·H_s, β={beta:.1f} | {r0:.4f} | {r1:.4f} | {tau:.2f} |")
    return rows


def validation_rows(tasks, seeds, designs) -> list[str]:
    rows = ["| task | design | success (1 mm) | success (1 cm) | final max err (m), mean | "
            "worst | 2% settling (s) | collisions |", "|---|---|---|---|---|---|---|---|"]
    print("\n".join(rows), flush=True)
    for task in tasks:
        for name in designs:
            runner = Runner(name, f"sampled:{name}", {"action_mode": "residual",
                                                       "reference": name,
                                                       "reference_input": "measured"})
            ep = rollout(runner, task, seeds, t_final=30.0, tol=0.01)
            fm = ep.metrics["final_max"]
            failed = np.array([r in ("collision", "non_finite") for r in ep.reason])
            ok1 = np.mean((fm < 1e-3) & ~failed)
            ok10 = np.mean((fm < 1e-2) & ~failed)
            rows.append(f"| {task} | {name} | {100 * ok1:.0f}% | {100 * ok10:.0f}% | "
                        f"{fm.mean():.3g} | {fm.max():.3g} | "
                        f"{ep.metrics['settling'].mean():.2f} | {int(failed.sum())} |")
            print(rows[-1], flush=True)
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+",
                   default=["tetrahedron", "digital_tetrahedron", "hard_tetrahedron"])
    p.add_argument("--seeds", type=int, default=50, help="validation seeds per task and design")
    p.add_argument("--seed-start", type=int, default=5000,
                   help="first validation seed (held-out seeds start at 10000)")
    p.add_argument("--dt", type=float, default=0.05, help="control period of the linearisation")
    p.add_argument("--part", choices=("both", "linearisation", "validation"), default="both")
    args = p.parse_args(argv)
    if args.seed_start + args.seeds > 10_000:
        p.error("validation seeds must stay below the held-out seeds (10000)")
    if args.part in ("both", "linearisation"):
        print("\n".join(linearisation_rows(args.tasks[0], args.dt)), "\n", flush=True)
    if args.part in ("both", "validation"):
        designs = ["pid", "adaptive-zoh"]
        designs += [pid_variant(w, r) for w in (1.0, 1.25, 1.5, 2.0, 2.75, 3.5)
                    for r in (0.25, 0.5, 1.0)]
        designs += [adaptive_variant(b, s) for b, s in ((0.25, 0.33), (0.5, 0.33), (0.35, 0.5),
                                                         (0.35, 0.2))]
        designs += [integral_variant(k) for k in (0.25, 0.5, 1.0)]
        validation_rows(args.tasks, list(range(args.seed_start, args.seed_start + args.seeds)),
                        designs)


if __name__ == "__main__":
    main()
