"""An episode in the browser: one self-contained HTML file (``formation-env replay``).

A :class:`Recording` is what the viewer shows: positions ``q`` (T, N, 3) in m, the distance errors
``dist_err`` (T, E) = \\|z_k\\| - d_k in m of the formation's edges, and the Lyapunov function ``V``
and Hamiltonian ``H`` (T,) in J, on the time grid ``t`` (T,) in s. It comes from

- :func:`from_simulation`: the ``.npz`` that ``formation-env simulate`` writes (the scenario is
  rebuilt from the ``config`` stored in it, for its edges and planar agents), or
- :func:`record_episode`: one episode of any policy spec of ``formation-env evaluate`` on a
  task and a seed, stepped as :func:`formation_env.evaluation.rollout` steps it (seed s is the
  env's ``reset(seed=s)``).

:func:`write_html` writes the page: the agents in 3D (drag to rotate, wheel to zoom; planar
agents blue, free agents orange), the plane z = 0 of the planar agents as a grid, each edge
coloured by \\|e_k\\| / d_k (green 0, yellow 5 %, red 10 % and more), a time slider and a play
button, and the curves of max_k \\|e_k\\| and of V and H beside it, with the current time marked.
The page needs no network: the renderer is a small canvas-2D projection written in the page's
own script (:data:`formation_env._replay_page.PAGE`), the data are inlined as JSON.

For tests and scripts the page exposes ``window.formationViewer``: ``state()`` (the frame, its
time and each agent's marker on the canvas, in CSS pixels), ``setFrame(k)``, ``play()``,
``pause()``, ``rotate(dyaw, dpitch)`` and ``zoom(factor)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_FRAMES = 1500
"""Most frames a page holds: a longer record is thinned to every k-th sample (the last kept)."""

ERROR_COLOUR_SCALE = 0.10
"""\\|e_k\\| / d_k at which an edge is drawn fully red (half of it: yellow)."""


@dataclass(frozen=True)
class Recording:
    """One episode as the viewer shows it (T frames, N agents, E edges).

    Attributes
    ----------
    title : str
        Shown above the scene (task, policy, seed).
    t : (T,) array
        Time of each frame, s, increasing.
    q : (T, N, 3) array
        Positions, m (finite).
    edges : (E, 2) int array
        The formation graph, agent indices.
    d : (E,) array
        Desired distances :math:`d_k`, m, > 0.
    dist_err : (T, E) array
        :math:`\\|z_k\\| - d_k`, m.
    planar : (N,) bool array
        Agents confined to the plane z = 0.
    names : tuple of str
        Agent names.
    V, H : (T,) arrays or None
        Lyapunov function and plant Hamiltonian, J (None: not recorded).
    """

    title: str
    t: np.ndarray
    q: np.ndarray
    edges: np.ndarray
    d: np.ndarray
    dist_err: np.ndarray
    planar: np.ndarray
    names: tuple
    V: np.ndarray | None = None
    H: np.ndarray | None = None

    def __post_init__(self) -> None:
        t, q, e = np.asarray(self.t), np.asarray(self.q), np.asarray(self.dist_err)
        if t.ndim != 1 or t.size < 1:
            raise ValueError(f"Recording: t must be a non-empty 1-D array of times (s), got shape "
                             f"{t.shape}")
        n = len(self.names)
        if q.shape != (t.size, n, 3):
            raise ValueError(f"Recording: q must have shape (T, N, 3) = ({t.size}, {n}, 3), got "
                             f"{q.shape}")
        ne = np.asarray(self.edges).shape[0]
        if e.shape != (t.size, ne):
            raise ValueError(f"Recording: dist_err must have shape (T, E) = ({t.size}, {ne}), got "
                             f"{e.shape}")
        if np.asarray(self.planar).shape != (n,):
            raise ValueError(f"Recording: planar must have shape (N,) = ({n},), got "
                             f"{np.asarray(self.planar).shape}")
        for name in ("V", "H"):
            v = getattr(self, name)
            if v is not None and np.shape(v) != t.shape:
                raise ValueError(f"Recording: {name} must have shape (T,) = ({t.size},), got "
                                 f"{np.shape(v)}")
        if not np.isfinite(q).all():
            raise ValueError("Recording: q holds non-finite positions; the viewer draws finite "
                             "states only")

    @property
    def n_frames(self) -> int:
        return int(np.asarray(self.t).size)

    def thinned(self, max_frames: int = MAX_FRAMES) -> Recording:
        """Every k-th frame (and the last), k the smallest giving at most ``max_frames``."""
        if max_frames < 2:
            raise ValueError(f"max_frames must be >= 2, got {max_frames}")
        if self.n_frames <= max_frames:
            return self
        k = math.ceil((self.n_frames - 1) / (max_frames - 1))
        idx = np.unique(np.r_[np.arange(0, self.n_frames, k), self.n_frames - 1])

        def pick(a):
            return None if a is None else np.asarray(a)[idx]

        return Recording(self.title, pick(self.t), pick(self.q), self.edges, self.d,
                         pick(self.dist_err), self.planar, self.names, pick(self.V),
                         pick(self.H))


# --- sources -------------------------------------------------------------------------------------


def from_simulation(path: str | Path) -> Recording:
    """The :class:`Recording` of an ``.npz`` written by ``formation-env simulate``.

    The file holds the trajectory (``t``, ``q``, ``dist_err``, ``V``, ``H``, ...) and its
    ``config`` (JSON); the scenario named there is rebuilt (with its ``seed`` and ``damping``)
    for the edges, the desired distances and the planar agents.

    Raises
    ------
    ValueError
        If the file is not such an ``.npz`` (names the missing entry, or the scenario that does
        not fit the recorded arrays).
    OSError
        If the file cannot be read.
    """
    from .task_registry import get_task

    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        if isinstance(exc, FileNotFoundError | PermissionError | IsADirectoryError):
            raise
        raise ValueError(f"{path}: not an .npz file written by formation-env simulate "
                         f"({exc})") from None
    with data:
        missing = [k for k in ("config", "t", "q", "dist_err") if k not in data.files]
        if missing:
            raise ValueError(f"{path}: not a formation-env simulate record: no "
                             f"{', '.join(missing)} (it holds {', '.join(data.files) or 'nothing'})")
        try:
            config = json.loads(str(data["config"]))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: its config is not JSON ({exc})") from None
        arrays = {k: np.asarray(data[k], dtype=float) for k in ("t", "q", "dist_err", "V", "H")
                  if k in data.files}
    name = config.get("scenario")
    if not isinstance(name, str):
        raise ValueError(f"{path}: its config names no scenario (got {name!r})")
    kwargs = {"seed": config["seed"]} if config.get("seed") is not None else {}
    scenario = get_task(name).make_scenario(damping=config.get("damping"), **kwargs)
    f, agents = scenario.formation, scenario.agents
    q = arrays["q"]
    if q.ndim != 3 or q.shape[1:] != (len(agents.names), 3):
        raise ValueError(f"{path}: q has shape {q.shape}, scenario {name!r} has "
                         f"{len(agents.names)} agents: (T, {len(agents.names)}, 3) expected")
    title = f"{name} / {config.get('controller', '?')} (simulate, {config.get('method', '?')})"
    return Recording(title, arrays["t"], q, np.asarray(f.edges), np.asarray(f.d, dtype=float),
                     arrays["dist_err"], np.asarray(agents.planar, dtype=bool),
                     tuple(agents.names), arrays.get("V"), arrays.get("H"))


def record_episode(policy: str, task: str, seed: int, options: dict | None = None,
                   t_final: float | None = None, trust: bool = False) -> Recording:
    """One episode of ``policy`` (a spec of :func:`formation_env.evaluation.evaluate`) on
    ``task`` from ``reset(seed=seed)``, every control period recorded.

    The arguments are checked by :func:`~formation_env.evaluation.plan_evaluation` (its
    :class:`~formation_env.evaluation.EvalInputError` names the bad one); the episode is stepped
    as an evaluation steps it (same stepper, same seed), until it ends or ``t_final`` s (default:
    the task's ``max_steps * dt``). ``trust``: a saved SB3 model (which unpickles) may be
    loaded (:func:`formation_env.saved.load_policy`); without it, its
    :class:`~formation_env.saved.UntrustedPickleError` says how to opt in.
    """
    from .envs.task import reason_name
    from .evaluation import plan_evaluation, split_observations, start_episodes

    plan = plan_evaluation([policy], task, n_seeds=1, seed_start=seed, options=options,
                           t_final=t_final, trust=trust)
    runner = plan.runners[0]
    ft, episodes, summary, dt, n_steps = start_episodes(runner, plan.env_scenario,
                                                        plan.seeds[:1], plan.t_final)
    qs, errs, vs, hs = [], [], [], []

    def keep(summary):
        b = episodes.batch
        qs.append(b.q[0].copy())
        errs.append(np.asarray(summary.err[0], dtype=float).copy())
        en = ft.episode_energies(summary.stats.tolist()[0], b.acc.tolist()[0])
        vs.append(en["V"])
        hs.append(en["H"])

    keep(summary)
    end = None
    for _ in range(n_steps):
        tr = episodes.step(runner.act(ft, split_observations(ft, summary.obs)))
        summary = tr.summary
        keep(summary)
        if tr.terminated[0] or tr.truncated[0]:
            end = reason_name(tr.reason[0])
            break
    t = dt * np.arange(len(qs))
    f = ft.formation
    title = f"{plan.scenario} / {runner.label} / seed {int(plan.seeds[0])}"
    if end not in (None, "time_limit"):
        title += f" (ended: {end} at {t[-1]:.2f} s)"
    return Recording(title, t, np.array(qs), np.asarray(f.edges), np.asarray(f.d, dtype=float),
                     np.array(errs), np.asarray(ft.agents.planar, dtype=bool), tuple(ft.names),
                     np.array(vs), np.array(hs))


# --- the page ------------------------------------------------------------------------------------


def _rounded(a, digits: int = 5) -> list:
    """A JSON-ready nested list, rounded (finite entries only; others become null)."""
    a = np.asarray(a, dtype=float)
    out = np.round(a, digits).astype(object)
    out[~np.isfinite(a)] = None
    return out.tolist()


def page_data(rec: Recording) -> dict:
    """What the page's script reads (``DATA``): plain lists, rounded to 10 um / 10 us."""
    return {
        "title": rec.title,
        "t": _rounded(rec.t, 5),
        "q": _rounded(rec.q, 5),
        "edges": np.asarray(rec.edges, dtype=int).tolist(),
        "d": _rounded(rec.d, 6),
        "err": _rounded(rec.dist_err, 6),
        "planar": [bool(x) for x in rec.planar],
        "names": list(rec.names),
        "V": None if rec.V is None else _rounded(rec.V, 6),
        "H": None if rec.H is None else _rounded(rec.H, 6),
        "colourScale": ERROR_COLOUR_SCALE,
    }


def render_html(rec: Recording, max_frames: int = MAX_FRAMES) -> str:
    """The page of ``rec`` (thinned to ``max_frames``), as one HTML string."""
    from ._replay_page import DATA_PLACEHOLDER, PAGE, TITLE_PLACEHOLDER

    data = json.dumps(page_data(rec.thinned(max_frames)), separators=(",", ":"),
                      allow_nan=False)
    # inside <script>: no "</" may end it early
    data = data.replace("</", "<\\/")
    title = (rec.title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;"))
    return PAGE.replace(TITLE_PLACEHOLDER, title).replace(DATA_PLACEHOLDER, data)


def write_html(rec: Recording, path: str | Path, max_frames: int = MAX_FRAMES) -> Path:
    """Write the page of ``rec`` to ``path`` (parents created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_html(rec, max_frames), encoding="utf-8")
    return path
