"""An independent, deliberately plain implementation of the closed loop for scipy's solve_ivp.

Written from docs/model.md with explicit loops over agents and edges; it shares no code with the
package, so agreement with it checks the package's vectorised core.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp


def closed_loop_rhs(t, x, *, m, planar, g, c, R_d, damping, edges, d, K, ell, controller,
                    gamma=None, k_v=None):
    n = len(m)
    q = x[: 3 * n].reshape(n, 3)
    p = x[3 * n: 6 * n].reshape(n, 3)
    theta = x[6 * n: 9 * n].reshape(n, 3)
    v = p / np.asarray(m)[:, None]

    def xi(vv):
        return {"paper": vv, "quadratic": np.abs(vv), "linear": np.ones(3),
                "none": np.zeros(3)}[damping]

    grad = np.zeros((n, 3))
    for k, (i, j) in enumerate(edges):
        z = q[i] - q[j]
        nz = np.linalg.norm(z)
        e = nz**ell - d[k] ** ell
        f = K[k] * e * nz ** (ell - 2) * z
        grad[i] += f
        grad[j] -= f
    dq = np.zeros((n, 3))
    dp = np.zeros((n, 3))
    dth = np.zeros((n, 3))
    diss = 0.0
    for i in range(n):
        vi = v[i].copy()
        R_v = c[i] * xi(vi)
        if controller == "ida-pbc":
            u = m[i] * g[i] + (R_v - R_d[i]) * vi - grad[i]
        elif controller == "adaptive":
            u = m[i] * g[i] + (theta[i] * xi(vi) - R_d[i]) * vi - grad[i]
            dth[i] = -gamma[i] * xi(vi) * vi**2
        elif controller == "gradient":
            u = m[i] * g[i] - k_v[i] * vi - grad[i]
        else:
            u = np.zeros(3)
        f = -m[i] * g[i] - R_v * vi + u
        if planar[i]:
            f[2] = 0.0  # the constraint force cancels the z-force
            vi[2] = 0.0
        dq[i] = vi
        dp[i] = f
        diss += vi @ (R_d[i] * vi)
    return np.concatenate([dq.ravel(), dp.ravel(), dth.ravel(), [diss]])


def reference_solution(scenario, controller, t_eval, *, theta0=None, gamma=1.0, rtol=1e-11,
                       atol=1e-12, q0=None, p0=None):
    """DOP853 solution at ``t_eval``: returns q (T, N, 3), p (T, N, 3), theta, dissipated (T,)."""
    a, f = scenario.agents, scenario.formation
    n = a.n_agents
    q0 = np.asarray(scenario.q0 if q0 is None else q0, dtype=float)
    p0 = np.asarray(scenario.p0 if p0 is None else p0, dtype=float)
    th0 = np.zeros((n, 3)) if theta0 is None else np.broadcast_to(theta0, (n, 3))
    x0 = np.concatenate([q0.ravel(), p0.ravel(), np.asarray(th0, float).ravel(), [0.0]])
    kw = dict(m=np.asarray(a.m), planar=np.asarray(a.planar), g=np.asarray(a.g),
              c=np.asarray(a.c), R_d=np.asarray(a.R_d), damping=a.damping,
              edges=np.asarray(f.edges).tolist(), d=np.asarray(f.d), K=np.asarray(f.K),
              ell=f.ell, controller=controller,
              gamma=np.broadcast_to(np.asarray(gamma, float), (n, 3)) if np.ndim(gamma) < 2
              else np.asarray(gamma), k_v=np.asarray(a.R_d))
    sol = solve_ivp(lambda t, x: closed_loop_rhs(t, x, **kw), (t_eval[0], t_eval[-1]), x0,
                    method="DOP853", t_eval=t_eval,
                    rtol=rtol, atol=atol)
    assert sol.success, sol.message
    y = sol.y.T
    return (y[:, : 3 * n].reshape(-1, n, 3), y[:, 3 * n: 6 * n].reshape(-1, n, 3),
            y[:, 6 * n: 9 * n].reshape(-1, n, 3), y[:, -1])
