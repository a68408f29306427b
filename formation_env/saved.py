"""Saved policies: the one on-disk format of trained models, its writer and its loader.

Every script that trains a model (``baselines/ppo.py``, ``baselines/sac.py``,
``examples/parameter_sharing.py --save``) writes it with :func:`save_policy`, and
``formation-env evaluate`` reads it with :func:`load_policy`. A saved policy is a directory::

    <run_dir>/
        model.zip           the Stable-Baselines3 model (``model.save``)
        model.json          everything needed to act with it (below)
        vecnormalize.npz    observation statistics, when ``"normalize": true``: arrays
                            ``mean``, ``var`` (the observation's shape) and scalars ``count``,
                            ``clip_obs``, ``epsilon`` (:class:`ObsNormalization`); runs saved
                            before it hold them pickled in ``vecnormalize.pkl``

``model.json`` (``format_version`` 1; every key is required unless marked optional)::

    {
      "format": "formation_env.saved_policy",
      "format_version": 1,
      "package_version": "0.1.0",          formation_env that wrote it
      "sb3_version": "2.7.0",              optional: stable_baselines3 that wrote it
      "sb3_class": "PPO",                  stable_baselines3 class that loads model.zip
      "algo": "rppo",                      the trainer's name of its algorithm
      "task": "hard_tetrahedron",          a task of formation_env.task_registry
      "env_options": {"dt": 0.05, ...},    every EnvConfig option of the training env, resolved
                                           (the task's defaults, then the trainer's overrides)
      "interface": {"dt": 0.05, "substeps": 5, "method": "rk4", "action_mode": "residual",
                    "reference": "adaptive", "gamma": 1.0, "u_max": 100.0,
                    "residual_scale": 10.0, "frame": "world", "obs_theta": true,
                    "obs_u_ref": true, "obs_time": false},
                                           the options the policy needs to act (control period,
                                           what an action means, which blocks it observes):
                                           evaluation runs the policy with these on the
                                           evaluated task's physics; keys of INTERFACE_OPTIONS
      "view": "centralized",               "centralized" or "shared" (below)
      "observation_shape": [64],           the model's observation shape
      "action_shape": [11],                the model's action shape
      "normalize": true,                   observations go through vecnormalize.npz
      "total_timesteps": 800000,           optional: env steps trained
      "extra": {...}                       optional: free-form (trainer arguments, wall time)
    }

Views (how the model sees the team):

- ``"centralized"``: one model for the team, as :class:`~formation_env.FormationGymEnv`: the
  observation is every agent's observation concatenated in agent order (``task.obs_total``), the
  action every agent's action concatenated (sum of the agents' dimensions);
- ``"shared"``: one model per agent, shared by all (parameter sharing,
  :class:`~formation_env.wrappers.PaddedParallelEnv`): an agent's observation is zero-padded at
  the end to ``observation_shape``, and agent i uses the first n_i (2 planar, 3 free) entries of
  the action.

MLP policies (``format_version`` 2, written by :func:`save_mlp_policy`; the trainers on the
batched env, ``baselines/vec_ppo.py``, write them) hold their weights in ``policy.npz`` instead of
``model.zip``: no SB3 and no torch is needed to act with them. Their ``model.json`` has
``"backend": "mlp"``, no ``sb3_class`` and ``"networks"``: one entry per network, each
``{"observation_shape": [d], "action_shape": [k], "layers": L}`` (weights ``<name>/<l>/W`` (in,
out) and ``<name>/<l>/b`` of the npz, tanh between layers, linear output). Their views:

- ``"centralized"``: one network ``"team"`` as above;
- ``"grouped"``: one network per agent kind, ``"planar"`` and ``"free"`` (those the task has);
  agent i of a kind acts on its own observation zero-padded to the network's width, with the
  network's action (2 or 3 entries), as :class:`~formation_env.envs.vector.FormationVectorEnv`
  with ``view="grouped"`` gives them.

Trust: an SB3 ``model.zip`` and a ``vecnormalize.pkl`` are unpickled when loaded, and
unpickling a file runs whatever code it holds. They load only with ``trust=True``
(:func:`load_policy`; ``--trust-pickle`` on the command line): ``UntrustedPickleError``
otherwise. ``model.json``, ``policy.npz`` and ``vecnormalize.npz`` are read without unpickling
(``np.load(..., allow_pickle=False)``): an MLP policy loads without trust
(``docs/saved_policies.md``).

In memory, a ``model.json`` is one dataclass per format: :class:`SB3Meta` (``format_version``
1, an SB3 ``model.zip``) and :class:`MLPMeta` (``format_version`` 2, ``"backend": "mlp"``, a
``policy.npz``); :func:`read_model_json` reads and checks one, the writers write them. A
``model.json`` without ``format_version`` (format 0, written by the training scripts before this
module existed) is no longer read: the error says so and how to save the model again.

Actions are in [-1, 1] (clipped, exactly as the envs clip a float32 action). For example::

    from formation_env.saved import load_policy
    policy = load_policy("runs/hard_tetrahedron__rsac__0__1797125401", trust=True)  # SB3
    env = policy.make_env()              # the env it was trained on (shared: a ParallelEnv)
    obs, _ = env.reset(seed=10_000)
    obs, *_ = env.step(policy.act(obs))  # deterministic actions
"""

from __future__ import annotations

import json
import math
import pickle
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeAlias

import numpy as np

from .core import checks
from .envs.layout import OBS_OPTIONS

if TYPE_CHECKING:
    from .envs.gym_env import FormationGymEnv
    from .envs.parallel import FormationParallelEnv
    from .envs.task import EnvConfig, FormationTask

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "INTERFACE_OPTIONS",
    "VIEWS",
    "MLPMeta",
    "NetworkShape",
    "ObsNormalization",
    "SB3Meta",
    "SavedPolicy",
    "UntrustedPickleError",
    "load_policy",
    "mlp_act",
    "privileged_base",
    "read_meta",
    "read_model_json",
    "save_mlp_policy",
    "save_policy",
]

FORMAT = "formation_env.saved_policy"
"""Value of the ``format`` key of ``model.json``."""

FORMAT_VERSION = 2
"""The newest ``format_version`` this module reads. It writes 1 for SB3 models (the format has
not changed for them) and 2 for MLP policies (``"backend": "mlp"``, which version 2 added)."""

VIEWS = ("centralized", "shared", "grouped")
"""How a model sees the team: one flat observation/action, one padded per agent, or one network
per agent kind (MLP policies only)."""

BACKENDS = ("sb3", "mlp")
"""What holds the weights: an SB3 ``model.zip``, or a plain tanh MLP in ``policy.npz``."""

INTERFACE_OPTIONS = ("dt", "substeps", "method", "action_mode", "reference", "reference_input",
                     "gamma", "u_max", "residual_scale", "frame", *OBS_OPTIONS)
"""Env options that belong to how a learned policy acts and observes; everything else (physics,
initial states, sensor noise, horizon) belongs to the task it is evaluated on."""

_NOT_RECORDED = ("scenario", "render_mode")  # EnvConfig fields that are not env_options

MODEL, META, NPZ = "model.zip", "model.json", "policy.npz"
VECNORM, VECNORM_PICKLE = "vecnormalize.npz", "vecnormalize.pkl"  # the latter: older runs


class UntrustedPickleError(ValueError):
    """A file that loads by unpickling (an SB3 ``model.zip``, a ``vecnormalize.pkl``) was to be
    loaded without ``trust=True``: unpickling runs whatever code the file holds."""


def _untrusted(path: str | Path, what: str) -> UntrustedPickleError:
    return UntrustedPickleError(
        f"model {path}: {what} is loaded by unpickling, which runs any code the file holds; "
        "load it only from a source you trust: load_policy(..., trust=True), or --trust-pickle "
        "on the command line (see docs/saved_policies.md)")


@dataclass(frozen=True, eq=False)
class ObsNormalization:
    """Running observation statistics of SB3's ``VecNormalize``, as arrays (``vecnormalize.npz``).

    .. math:: \\tilde o = \\mathrm{clip}\\big((o - \\mu) / \\sqrt{\\sigma^2 + \\epsilon},
              -c, c\\big)

    Attributes
    ----------
    mean, var : ndarray
        :math:`\\mu` and :math:`\\sigma^2`, per observation entry (observation units, squared).
    count : float
        Number of observations the statistics were computed from.
    clip_obs : float
        :math:`c`, bound of a normalised entry.
    epsilon : float
        :math:`\\epsilon` (squared observation units).
    """

    mean: np.ndarray
    var: np.ndarray
    count: float
    clip_obs: float
    epsilon: float

    @classmethod
    def from_vecnormalize(cls, vecnormalize: Any) -> ObsNormalization:
        """The statistics of an SB3 ``VecNormalize`` (ValueError unless they are arrays)."""
        rms: Any = getattr(vecnormalize, "obs_rms", None)
        if not getattr(vecnormalize, "norm_obs", True):
            raise ValueError("vecnormalize: norm_obs=False (observations are not normalised): "
                             "save without vecnormalize")
        if not isinstance(getattr(rms, "mean", None), np.ndarray):
            raise ValueError(f"vecnormalize: expected a VecNormalize of a Box observation space "
                             f"(obs_rms with array mean and var), got {type(vecnormalize).__name__}")
        return cls.checked(rms.mean, rms.var, rms.count, vecnormalize.clip_obs,
                           vecnormalize.epsilon, "vecnormalize")

    @classmethod
    def checked(cls, mean: Any, var: Any, count: Any, clip_obs: Any, epsilon: Any,
                where: str) -> ObsNormalization:
        """Statistics checked (ValueError naming ``where`` and the array): real, finite,
        ``var >= 0`` of ``mean``'s shape, ``count >= 0``, ``clip_obs > 0``, ``epsilon > 0``."""
        arrays = {"mean": mean, "var": var}
        for name, x in arrays.items():
            if not (isinstance(x, np.ndarray) and x.dtype.kind in "fiu" and x.ndim >= 1):
                raise ValueError(f"{where}: {name} must be an array of real numbers, got "
                                 f"{checks.short_repr(x)}")
            if not np.isfinite(x).all():
                raise ValueError(f"{where}: {name} has non-finite entries")
        if var.shape != mean.shape or (var < 0).any():
            raise ValueError(f"{where}: var must be >= 0 of mean's shape {mean.shape}, got shape "
                             f"{var.shape}")
        scalars = {}
        for name, x, lo in (("count", count, 0.0), ("clip_obs", clip_obs, None),
                            ("epsilon", epsilon, None)):
            x = np.asarray(x)
            if x.shape != () or x.dtype.kind not in "fiu" or not np.isfinite(x) or (
                    x < lo if lo is not None else x <= 0):
                raise ValueError(f"{where}: {name} must be a finite number "
                                 f"{'>= 0' if lo is not None else '> 0'}, got "
                                 f"{checks.short_repr(x)}")
            scalars[name] = float(x)
        return cls(np.asarray(mean, np.float64), np.asarray(var, np.float64), **scalars)

    def save(self, path: str | Path) -> None:
        """Write the arrays to the npz ``path``."""
        np.savez(path, mean=self.mean, var=self.var, count=self.count, clip_obs=self.clip_obs,
                 epsilon=self.epsilon)

    @classmethod
    def load(cls, path: str | Path) -> ObsNormalization:
        """Read an npz written by :meth:`save` (no unpickling; ValueError naming the file)."""
        names = ("mean", "var", "count", "clip_obs", "epsilon")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in names if k not in z.files]
                data = {k: z[k] for k in names if k not in missing}
        except Exception as exc:  # a corrupt or foreign file can fail in any way: say which
            raise ValueError(f"{path}: cannot read it as an npz of observation statistics "
                             f"({type(exc).__name__}: {exc})") from None
        if missing:
            raise ValueError(f"{path}: missing arrays {missing} (it must hold {list(names)})")
        return cls.checked(data["mean"], data["var"], data["count"], data["clip_obs"],
                           data["epsilon"], where=str(path))

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """Normalised observations (what ``VecNormalize.normalize_obs`` gives)."""
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs,
                       self.clip_obs)


# --- the formats of model.json -------------------------------------------------------------

Shape: TypeAlias = tuple[int, ...]


@dataclass(frozen=True)
class SB3Meta:
    """The ``model.json`` of a Stable-Baselines3 model (``format_version`` 1; the model is the
    ``model.zip`` beside it). The keys are those of the module docstring, checked."""

    sb3_class: str
    """The stable_baselines3 class that loads ``model.zip`` (``"PPO"``, ``"SAC"``, ...)."""
    algo: str
    task: str
    """A task of :mod:`formation_env.task_registry` (its canonical name)."""
    env_options: dict[str, Any]
    """Every EnvConfig option of the training env, resolved."""
    interface: dict[str, Any]
    """The options the policy needs to act (keys of :data:`INTERFACE_OPTIONS`)."""
    view: str
    """``"centralized"`` or ``"shared"``."""
    observation_shape: Shape
    action_shape: Shape
    normalize: bool
    """Observations go through ``vecnormalize.npz`` (or an older run's ``vecnormalize.pkl``)."""
    total_timesteps: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    package_version: str | None = None
    sb3_version: str | None = None
    format_version: int = 1

    backend: ClassVar[str] = "sb3"
    views: ClassVar[tuple[str, ...]] = ("centralized", "shared")

    def to_json(self) -> dict[str, Any]:
        """The ``model.json`` object (the keys in the order they are written)."""
        return {
            "format": FORMAT, "format_version": self.format_version,
            "package_version": self.package_version, "sb3_version": self.sb3_version,
            "sb3_class": self.sb3_class, "algo": self.algo, "task": self.task,
            "env_options": self.env_options, "interface": self.interface, "view": self.view,
            "observation_shape": list(self.observation_shape),
            "action_shape": list(self.action_shape), "normalize": self.normalize,
            "total_timesteps": self.total_timesteps, "extra": self.extra,
        }


@dataclass(frozen=True)
class NetworkShape:
    """One network of an MLP policy: its input and output widths and its number of layers
    (weights ``<name>/<l>/W`` and ``<name>/<l>/b`` of ``policy.npz``, l < ``layers``)."""

    observation_shape: Shape
    action_shape: Shape
    layers: int


@dataclass(frozen=True)
class MLPMeta:
    """The ``model.json`` of a tanh MLP policy (``format_version`` 2, ``"backend": "mlp"``; the
    weights are the ``policy.npz`` beside it). The keys are those of the module docstring,
    checked; MLP policies see raw observations (``"normalize": false``)."""

    algo: str
    task: str
    """A task of :mod:`formation_env.task_registry` (its canonical name)."""
    env_options: dict[str, Any]
    """Every EnvConfig option of the training env, resolved."""
    interface: dict[str, Any]
    """The options the policy needs to act (keys of :data:`INTERFACE_OPTIONS`)."""
    view: str
    """``"centralized"`` (one network ``"team"``) or ``"grouped"`` (one per agent kind)."""
    networks: dict[str, NetworkShape]
    total_timesteps: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    package_version: str | None = None
    format_version: int = 2

    backend: ClassVar[str] = "mlp"
    views: ClassVar[tuple[str, ...]] = ("centralized", "grouped")
    normalize: ClassVar[bool] = False
    sb3_class: ClassVar[None] = None

    def to_json(self) -> dict[str, Any]:
        """The ``model.json`` object (the keys in the order they are written)."""
        return {
            "format": FORMAT, "format_version": self.format_version,
            "package_version": self.package_version, "backend": self.backend,
            "algo": self.algo, "task": self.task, "env_options": self.env_options,
            "interface": self.interface, "view": self.view,
            "networks": {k: {"observation_shape": list(n.observation_shape),
                             "action_shape": list(n.action_shape), "layers": n.layers}
                         for k, n in self.networks.items()},
            "normalize": self.normalize, "total_timesteps": self.total_timesteps,
            "extra": self.extra,
        }


# --- writing ---------------------------------------------------------------------------------


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    return x


def _resolve(task: str, options: dict[str, Any]) -> tuple[str, EnvConfig]:
    """(task name, EnvConfig) of ``task`` with ``options``; ValueError for a bad one."""
    from .envs.task import EnvConfig
    from .task_registry import get_task

    if not isinstance(task, str):
        raise ValueError(f"task must be the name of a task of formation_env.task_registry, got "
                         f"{task!r}")
    name = get_task(task).name
    if "scenario" in options:
        raise ValueError("options must not contain 'scenario': the task names it")
    return name, EnvConfig.make(name, **options)


def _spaces(model: Any) -> tuple[Shape, Shape]:
    obs = tuple(int(x) for x in (getattr(model.observation_space, "shape", None) or ()))
    act = tuple(int(x) for x in (getattr(model.action_space, "shape", None) or ()))
    return obs, act


def _fit(view: str, obs: Shape, act: Shape, task: FormationTask, exact: bool = False) -> str | None:
    """Why a model with spaces ``obs``/``act`` cannot drive ``task`` in ``view`` (None: it can).

    Shared view: the padded spaces must be at least the task's widest (``exact``: equal to them,
    as the padded env of the task itself makes them)."""
    nf = [int(x) for x in task.n_free]
    if view == "shared":  # padded per-agent observations and actions
        if exact:
            ok = obs == (task.obs_max,) and act == (max(nf),)
        else:
            ok = len(obs) == len(act) == 1 and obs[0] >= task.obs_max and act[0] >= max(nf)
        want = f"({task.obs_max},) and ({max(nf)},)" + ("" if exact else " at least")
    else:
        ok = obs == (task.obs_total,) and act == (sum(nf),)
        want = f"({task.obs_total},) and ({sum(nf)},)"
    if ok:
        return None
    return (f"its observation and action shapes {obs} and {act} do not fit the {view} env of "
            f"this task, which needs {want}")


def save_policy(model: Any, run_dir: str | Path, *, task: str,
                options: dict[str, Any] | None = None,
                interface: Iterable[str] | None = None, algo: str, view: str,
                vecnormalize: Any = None, extra: dict[str, Any] | None = None) -> Path:
    """Save an SB3 ``model`` in the format of this module; return the path of ``model.zip``.

    Parameters
    ----------
    model : stable_baselines3 model
        The trained model (``model.save`` writes ``model.zip``).
    run_dir : path
        Directory to write to (created).
    task : str
        The task trained on (a name of :mod:`formation_env.task_registry`).
    options : dict
        The env options given on top of the task's own (what the env was built with);
        ``model.json`` records them resolved: every option of the training env.
    interface : names of env options, optional
        The options the policy needs to act (default :data:`INTERFACE_OPTIONS`).
    algo : str
        Name of the algorithm (``"ppo"``, ``"rsac"``, ...).
    view : str
        ``"centralized"`` or ``"shared"`` (see the module docstring).
    vecnormalize : VecNormalize, optional
        Observation statistics, written as arrays to ``vecnormalize.npz``
        (:class:`ObsNormalization`; nothing is pickled).
    extra : dict, optional
        Free-form JSON-serialisable information (trainer arguments, wall time, ...).

    Raises ValueError (before writing anything) for an unknown task, bad options, an unknown
    view or interface option, or a model whose spaces do not fit the task in that view.
    """
    import formation_env

    from .envs.task import FormationTask

    options = dict(options or {})
    name, cfg = _resolve(task, options)
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    keys = list(INTERFACE_OPTIONS if interface is None else interface)
    bad = [k for k in keys if k not in INTERFACE_OPTIONS]
    if bad:
        raise ValueError(f"interface: {bad} are not interface options; those are "
                         f"{list(INTERFACE_OPTIONS)}")
    obs, act = _spaces(model)
    why = _fit(view, obs, act, FormationTask(cfg), exact=True)
    if why:
        raise ValueError(f"model of task {name!r} with options {options}: {why}")
    stats = None if vecnormalize is None else ObsNormalization.from_vecnormalize(vecnormalize)
    if stats is not None and stats.mean.shape != obs:
        raise ValueError(f"vecnormalize: its statistics have shape {stats.mean.shape}, the "
                         f"model's observations {obs}")
    resolved = {k: v for k, v in asdict(cfg).items() if k not in _NOT_RECORDED}
    try:
        import stable_baselines3

        sb3_version = stable_baselines3.__version__
    except ImportError:  # pragma: no cover - a model without SB3 installed cannot exist
        sb3_version = None
    meta = SB3Meta(  # format_version 1: unchanged for SB3 models by version 2
        sb3_class=type(model).__name__, algo=str(algo), task=name, env_options=resolved,
        interface={k: resolved[k] for k in keys}, view=view, observation_shape=obs,
        action_shape=act, normalize=vecnormalize is not None,
        total_timesteps=int(getattr(model, "num_timesteps", 0)), extra=dict(extra or {}),
        package_version=formation_env.__version__, sb3_version=sb3_version)
    text = json.dumps(_jsonable(meta.to_json()), indent=2)  # a TypeError: before writing anything
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    model.save(run_dir / MODEL)
    if stats is not None:
        stats.save(run_dir / VECNORM)
    (run_dir / META).write_text(text + "\n")
    return run_dir / MODEL


def _kind_groups(task: FormationTask) -> dict[str, np.ndarray]:
    """Agent indices per kind (``planar``, ``free``) of a FormationTask, kinds it has only."""
    planar = np.asarray(task.agents.planar, dtype=bool)
    groups = {"planar": np.flatnonzero(planar), "free": np.flatnonzero(~planar)}
    return {k: v for k, v in groups.items() if v.size}


def mlp_shapes(view: str, task: FormationTask) -> dict[str, tuple[tuple[int], tuple[int]]]:
    """``{network: (observation_shape, action_shape)}`` an MLP policy needs for ``task``."""
    if view == "centralized":
        return {"team": ((int(task.obs_total),), (int(np.sum(task.n_free)),))}
    if view == "grouped":
        return {k: ((int(np.max(task.obs_dims[idx])),), (2 if k == "planar" else 3,))
                for k, idx in _kind_groups(task).items()}
    raise ValueError(f"an MLP policy's view must be 'centralized' or 'grouped', got {view!r}")


def _mlp_fit(view: str, networks: dict[str, tuple[Sequence[int], Sequence[int]]],
             task: FormationTask) -> str | None:
    """Why MLP ``networks`` ({name: (obs_shape, act_shape)}) cannot drive ``task``."""
    want = mlp_shapes(view, task)
    got = {k: (tuple(v[0]), tuple(v[1])) for k, v in networks.items()}
    if view == "grouped":  # a network per kind of this task; padded widths may be larger
        ok = set(want) <= set(got) and all(
            got[k][1] == want[k][1] and got[k][0][0] >= want[k][0][0] for k in want)
    else:
        ok = got == want
    if ok:
        return None
    return (f"its networks {got} do not fit the {view} view of this task, which needs "
            f"{want}" + (" (observation widths at least)" if view == "grouped" else ""))


def _weights(x: object, key: str, where: str) -> np.ndarray:
    """Weights ``x`` (the npz member ``key``) as float32: ValueError naming ``where`` and
    ``key`` unless they are an array of real numbers that is finite as float32 (a weight that
    is finite as float64 but beyond float32's range, 3.4e38, would be inf and make every action
    NaN)."""
    if not isinstance(x, np.ndarray):
        raise ValueError(f"{where}: {key} must be an array, got {type(x).__name__}")
    if x.dtype.kind not in "fiu":
        raise ValueError(f"{where}: {key} must be real numbers, got dtype {x.dtype}")
    if not np.isfinite(x).all():
        raise ValueError(f"{where}: {key} has non-finite entries")
    with np.errstate(over="ignore"):
        w = x.astype(np.float32)
    if not np.isfinite(w).all():
        raise ValueError(f"{where}: {key} has entries beyond the float32 range (largest |entry| "
                         f"{float(np.max(np.abs(x))):.3g}; float32 holds up to "
                         f"{float(np.finfo(np.float32).max):.3g})")
    return w


def save_mlp_policy(networks: dict[str, Sequence[tuple[Any, Any]]], run_dir: str | Path, *,
                    task: str, options: dict[str, Any] | None = None,
                    algo: str, view: str, total_timesteps: int | None = None,
                    extra: dict | None = None) -> Path:
    """Save a tanh MLP policy (``format_version`` 2); return the path of ``policy.npz``.

    ``networks`` maps each network name (``"team"`` for the centralized view, ``"planar"`` /
    ``"free"`` for the grouped one) to its layers, a list of ``(W, b)`` with W (in, out): tanh
    after every layer but the last, whose output is the mean action (clipped to [-1, 1] when
    acting). The other arguments are those of :func:`save_policy`. ValueError (before writing
    anything) for an unknown task or view, bad options, or networks that do not fit the task.
    """
    import formation_env

    from .envs.task import FormationTask

    options = dict(options or {})
    name, cfg = _resolve(task, options)
    arrays: dict[str, Any] = {}
    shapes: dict[str, tuple[Shape, Shape, int]] = {}
    if not isinstance(algo, str) or not algo:
        raise ValueError(f"algo must be a non-empty string, got {algo!r}")
    if total_timesteps is not None:
        checks.integer("total_timesteps", total_timesteps, 0, 10**15)
    for net, given in networks.items():
        layers = [tuple(_weights(np.asarray(x), f"{net}/{i}/{k}", f"network {net!r} layer {i}")
                        for k, x in (("W", w), ("b", b))) for i, (w, b) in enumerate(given)]
        for i, (w, b) in enumerate(layers):
            if w.ndim != 2 or b.shape != (w.shape[1],) or (
                    i and w.shape[0] != layers[i - 1][0].shape[1]):
                raise ValueError(f"network {net!r}: layer {i} has W {w.shape} and b {b.shape}, "
                                 "which do not chain (W is (in, out), b is (out,))")
            arrays[f"{net}/{i}/W"], arrays[f"{net}/{i}/b"] = w, b
        if not layers:
            raise ValueError(f"network {net!r} has no layers")
        shapes[net] = ((layers[0][0].shape[0],), (layers[-1][0].shape[1],), len(layers))
    why = _mlp_fit(view, {k: v[:2] for k, v in shapes.items()}, FormationTask(cfg))
    if why:
        raise ValueError(f"MLP policy of task {name!r} with options {options}: {why}")
    resolved = {k: v for k, v in asdict(cfg).items() if k not in _NOT_RECORDED}
    meta = MLPMeta(
        algo=str(algo), task=name, env_options=resolved,
        interface={k: resolved[k] for k in INTERFACE_OPTIONS}, view=view,
        networks={k: NetworkShape(o, a, n) for k, (o, a, n) in shapes.items()},
        total_timesteps=None if total_timesteps is None else int(total_timesteps),
        extra=dict(extra or {}), package_version=formation_env.__version__)
    text = json.dumps(_jsonable(meta.to_json()), indent=2)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    np.savez(run_dir / NPZ, **arrays)
    (run_dir / META).write_text(text + "\n")
    return run_dir / NPZ


def mlp_forward(layers: Sequence[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    """The MLP's output for inputs ``x`` (..., in): tanh hidden layers, linear output."""
    h = np.asarray(x, dtype=np.float32)
    for w, b in layers[:-1]:
        h = np.tanh(h @ w + b)
    w, b = layers[-1]
    return h @ w + b


def mlp_act(view: str, networks: dict[str, Sequence[tuple[np.ndarray, np.ndarray]]],
            task: FormationTask, observations: Sequence[np.ndarray]) -> np.ndarray:
    """Deterministic actions (B, N, 3) in [-1, 1] of MLP ``networks`` ({name: layers}) in
    ``view`` for every agent of ``task`` (a FormationTask) from the per-agent observations (a list
    of N arrays (B, obs_dim_i)), zero-padded as the vector env pads them."""
    n = observations[0].shape[0]
    out = np.zeros((n, task.n_agents, 3))
    if view == "grouped":
        for kind, idx in _kind_groups(task).items():
            layers = networks[kind]
            obs = np.zeros((n, idx.size, layers[0][0].shape[0]), dtype=np.float32)
            for g, i in enumerate(idx):
                obs[:, g, : observations[i].shape[1]] = observations[i]
            a = np.clip(mlp_forward(layers, obs).astype(np.float64), -1.0, 1.0)
            out[:, idx, : a.shape[2]] = a
        return out
    a = np.clip(mlp_forward(networks["team"], np.concatenate(observations, axis=-1))
                .astype(np.float64), -1.0, 1.0)
    return _spread(a, task, out)


def _spread(a: np.ndarray, task: FormationTask, out: np.ndarray) -> np.ndarray:
    """Concatenated team actions (B, sum n_i) into ``out`` (B, N, 3), agent by agent."""
    k = 0
    for i in range(task.n_agents):
        nf = int(task.n_free[i])
        out[:, i, :nf] = a[:, k:k + nf]
        k += nf
    return out


# --- reading ---------------------------------------------------------------------------------


def _json_type(v: object) -> str:
    for types, name in ((bool, "a boolean"), ((int, float), "a number"), (str, "a string"),
                        (list, "an array"), (dict, "an object"), (type(None), "null")):
        if isinstance(v, types):
            return name
    return type(v).__name__


def _finite(v: object) -> bool:
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, (list, tuple)):
        return all(_finite(x) for x in v)
    return True


def _option_error(key: str, value: object) -> str | None:
    """Why env option ``key=value`` is invalid on its own (None: it is valid)."""
    from .envs.task import EnvConfig

    if checks.nesting_depth(value) > checks.MAX_OPTION_DEPTH:
        return f"{key} is nested more than {checks.MAX_OPTION_DEPTH} levels deep"
    if not _finite(value):
        return f"{key} must be finite, got {value!r}"
    try:
        EnvConfig.make("paper_tetrahedron", **{key: value})
    except (ValueError, TypeError) as exc:
        return str(exc)
    return None


def _tupled(options: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}


def read_meta(meta_path: str | Path) -> dict[str, Any]:
    """Read and check a ``model.json`` (:func:`read_model_json`); return it as the JSON object
    of its format, every optional key filled in."""
    return read_model_json(meta_path).to_json()


def _format_0(where: str, meta: dict[str, Any]) -> ValueError:
    return ValueError(
        f"{where}: a format-0 model.json (no 'format' and 'format_version' keys; it has "
        f"{sorted(meta)}), as the training scripts wrote before formation_env.saved existed; "
        "formation_env no longer reads it: save the model again with "
        "formation_env.saved.save_policy (load model.zip with stable_baselines3, pass the task "
        "and options it was trained with), or retrain it")


def read_model_json(meta_path: str | Path) -> SB3Meta | MLPMeta:
    """Read and check a ``model.json``: an :class:`SB3Meta` or an :class:`MLPMeta`.

    Raises ValueError naming the file and the offending key: unreadable, not JSON, not an
    object, a missing key, a wrong type or value, an option the env would reject, a format
    newer than this module reads, or format 0 (no ``format_version``), which it no longer reads.
    """
    where = str(meta_path)
    try:
        meta = json.loads(Path(meta_path).read_text())
    except OSError as exc:
        raise ValueError(f"{where}: cannot read it ({exc.strerror or exc})") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(f"{where}: not valid JSON ({exc})") from None
    except RecursionError:
        raise ValueError(f"{where}: not a model.json (its JSON is nested too deeply to read)") \
            from None
    if not isinstance(meta, dict):
        raise ValueError(f"{where}: must hold a JSON object, got {_json_type(meta)}")

    def need(key: str, ok: Callable[[Any], bool], expected: str, required: bool = True) -> None:
        if key not in meta:
            if required:
                raise ValueError(f"{where}: missing key {key!r} ({expected}); save models with "
                                 "formation_env.saved.save_policy")
            return
        if not ok(meta[key]):
            raise ValueError(f"{where}: key {key!r} must be {expected}, got {meta[key]!r}")

    def check_options(key: str, options: dict[str, Any]) -> None:
        for name in options:
            if why := _option_error(name, options[name]):
                raise ValueError(f"{where}: key '{key}.{name}' = "
                                 f"{checks.short_repr(options[name])}: {why}")

    def is_shape(v: object) -> bool:
        return (isinstance(v, list) and len(v) >= 1
                and all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in v))

    if "format_version" not in meta and "format" not in meta:
        raise _format_0(where, meta)
    need("format", lambda v: v == FORMAT, repr(FORMAT))
    need("format_version", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
         "an integer")
    if meta["format_version"] == 0:
        raise _format_0(where, meta)
    if meta["format_version"] > FORMAT_VERSION:
        raise ValueError(f"{where}: key 'format_version' is {meta['format_version']}, written by "
                         f"a newer formation_env (package_version "
                         f"{meta.get('package_version')!r}); this one reads up to "
                         f"{FORMAT_VERSION}: upgrade formation_env")
    need("backend", lambda v: v in BACKENDS, " or ".join(map(repr, BACKENDS)), required=False)
    fmt: type[SB3Meta] | type[MLPMeta] = MLPMeta if meta.get("backend") == "mlp" else SB3Meta
    if fmt is SB3Meta:
        need("sb3_class", lambda v: isinstance(v, str) and v.isidentifier(),
             "the name of a stable_baselines3 class (e.g. 'PPO')")
    need("algo", lambda v: isinstance(v, str) and v != "", "a non-empty string")
    need("task", lambda v: isinstance(v, str), "a task name")
    need("env_options", lambda v: isinstance(v, dict), "an object of env options")
    need("interface", lambda v: isinstance(v, dict)
         and all(k in INTERFACE_OPTIONS for k in v),
         f"an object of interface options (keys among {list(INTERFACE_OPTIONS)})")
    need("view", lambda v: v in fmt.views, " or ".join(map(repr, fmt.views)))
    if fmt is MLPMeta:
        def is_networks(v: object) -> bool:
            return isinstance(v, dict) and len(v) >= 1 and all(
                isinstance(n, dict) and is_shape(n.get("observation_shape"))
                and is_shape(n.get("action_shape")) and isinstance(n.get("layers"), int)
                and not isinstance(n.get("layers"), bool) and n["layers"] >= 1
                for n in v.values())

        need("networks", is_networks, "an object {name: {observation_shape, action_shape, "
                                      "layers}}")
        need("normalize", lambda v: v is False, "false (MLP policies see raw observations)")
    else:
        need("observation_shape", is_shape, "an array of integers >= 1")
        need("action_shape", is_shape, "an array of integers >= 1")
        need("normalize", lambda v: isinstance(v, bool), "true or false")
    need("total_timesteps", lambda v: v is None or (isinstance(v, int) and v >= 0),
         "an integer >= 0", required=False)
    need("extra", lambda v: isinstance(v, dict), "an object", required=False)
    need("package_version", lambda v: v is None or isinstance(v, str), "a version string",
         required=False)
    check_options("interface", meta["interface"])
    check_options("env_options", meta["env_options"])
    for key, value in meta["interface"].items():
        if key in meta["env_options"] and meta["env_options"][key] != value:
            raise ValueError(f"{where}: key 'interface.{key}' = {value!r} is not "
                             f"'env_options.{key}' = {meta['env_options'][key]!r}: the policy "
                             "acts as it was trained")
    from .task_registry import get_task

    try:
        get_task(meta["task"])
    except ValueError as exc:
        raise ValueError(f"{where}: key 'task': {exc}") from None
    try:
        task, _ = _resolve(meta["task"], _tupled(meta["env_options"]))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: key 'env_options': {exc}") from None
    common: dict[str, Any] = dict(
        algo=meta["algo"], task=task, env_options=meta["env_options"],
        interface=meta["interface"], view=meta["view"],
        total_timesteps=meta.get("total_timesteps"), extra=meta.get("extra", {}),
        package_version=meta.get("package_version"), format_version=meta["format_version"])
    if fmt is MLPMeta:
        return MLPMeta(**common, networks={
            k: NetworkShape(tuple(n["observation_shape"]), tuple(n["action_shape"]), n["layers"])
            for k, n in meta["networks"].items()})
    sb3_version = meta.get("sb3_version")
    return SB3Meta(**common, sb3_class=meta["sb3_class"],
                   observation_shape=tuple(meta["observation_shape"]),
                   action_shape=tuple(meta["action_shape"]), normalize=meta["normalize"],
                   sb3_version=sb3_version if isinstance(sb3_version, str) else None)


def _paths(path: str | Path) -> tuple[Path, Path]:
    """(model file, model.json) of a run directory, a model.zip / policy.npz or a model.json
    (the model file of a run directory or a json is read from the json's ``backend``)."""
    path = Path(path)
    if path.is_dir():
        path = path / META
    if path.suffix == ".npz":
        return path, path.with_name(META)
    if path.suffix == ".json":
        backend = "sb3"
        try:
            backend = json.loads(path.read_text()).get("backend", "sb3")
        except (OSError, ValueError, AttributeError, RecursionError):
            pass  # read_meta says what is wrong with it
        return (path.with_name(NPZ) if backend == "mlp" else path.with_suffix(".zip")), path
    if path.suffix != ".zip":
        raise ValueError(f"model {path}: expected a run directory, a .zip or .npz model or its "
                         ".json")
    return path, path.with_suffix(".json")


def load_policy(path: str | Path, *, trust: bool = False) -> SavedPolicy:
    """The :class:`SavedPolicy` saved at ``path`` (run directory, ``model.zip``, ``policy.npz``
    or ``model.json``).

    ``model.json`` is read and checked now (ValueError naming the file and the key); the model
    is loaded on first use (or by :meth:`SavedPolicy.load`). ``trust``: allow loading the
    files that unpickle (an SB3 ``model.zip``, a ``vecnormalize.pkl``), which can run any code
    they hold; without it they raise :class:`UntrustedPickleError` (a ValueError) when loaded.
    MLP policies never need it.
    """
    model_path, meta_path = _paths(path)
    if not meta_path.exists():
        raise ValueError(f"model {model_path}: no {meta_path.name} next to it (the env options "
                         "it was trained with); save models with formation_env.saved.save_policy")
    meta = read_model_json(meta_path)  # first: a bad json is named as such, not a missing model
    if not model_path.is_file():
        raise ValueError(f"model {model_path}: no such file (next to {meta_path.name}, whose "
                         f"backend is {meta.backend!r})")
    return SavedPolicy(model_path, meta_path, meta, trust=trust)


def privileged_base(options: dict) -> bool:
    """Whether env ``options`` embed a reference controller on the true state (residual mode
    with ``reference_input="true"``, the env's default): every action then adds to a force
    computed from the true state, inside every integrator stage."""
    return (options.get("action_mode") == "residual"
            and options.get("reference_input", "true") == "true")


class SavedPolicy:
    """A saved policy (SB3 or MLP): its ``model.json`` (checked) and its model (loaded lazily).

    ``format`` is the checked ``model.json`` (:class:`SB3Meta` or :class:`MLPMeta`); the
    attributes mirror it: ``task``, ``env_options``, ``interface``, ``view``, ``algo``,
    ``sb3_class``, ``observation_shape``, ``action_shape``, ``normalize``, ``backend`` and
    ``networks`` (MLP policies), and ``meta`` is its JSON object. ``path`` is the ``model.zip``
    (or ``policy.npz``); ``trust``: whether the files that unpickle may be loaded (see
    :func:`load_policy`).
    """

    def __init__(self, path: Path, meta_path: Path, meta: SB3Meta | MLPMeta, *,
                 trust: bool = False) -> None:
        self.path, self.meta_path, self.format = Path(path), Path(meta_path), meta
        self.trust = bool(trust)
        self.task: str = meta.task
        self.env_options: dict[str, Any] = _tupled(meta.env_options)
        self.interface: dict[str, Any] = _tupled(meta.interface)
        self.view: str = meta.view
        self.algo: str = meta.algo
        self.sb3_class: str | None = meta.sb3_class
        self.backend: str = meta.backend
        self.networks: dict[str, NetworkShape] | None = (
            meta.networks if isinstance(meta, MLPMeta) else None)
        self.normalize: bool = meta.normalize
        self.observation_shape: Shape | None = (
            meta.observation_shape if isinstance(meta, SB3Meta) else None)
        self.action_shape: Shape | None = meta.action_shape if isinstance(meta, SB3Meta) else None
        self._model: Any = None
        self._vecnorm: ObsNormalization | None = None
        self._layout: tuple[FormationTask, list[str], list[int], list[int]] | None = None

    @property
    def meta(self) -> dict[str, Any]:
        """The ``model.json`` object (``format`` as JSON, every optional key filled in)."""
        return self.format.to_json()

    @property
    def privileged(self) -> str | None:
        """Why this policy uses the true state (privileged information), or None if it acts
        on the agents' observations alone: its interface embeds a reference controller on the
        true state (``action_mode="residual"`` with ``reference_input="true"``: ``"privileged
        base"``), or it was trained by imitating a teacher that read the true state
        (``extra.privileged_teacher`` of ``model.json``, as ``baselines/dagger.py`` writes it:
        ``"privileged teacher"``)."""
        if privileged_base(self.interface):
            return "privileged base"
        if self.format.extra.get("privileged_teacher") is True:
            return "privileged teacher"
        return None

    def __repr__(self) -> str:
        return (f"SavedPolicy({str(self.path)!r}, algo={self.algo!r}, task={self.task!r}, "
                f"view={self.view!r})")

    # --- loading -------------------------------------------------------------------------------

    @property
    def model(self) -> Any:
        """The SB3 model, or for an MLP policy ``{network: [(W, b), ...]}`` (loaded on first
        access)."""
        if self._model is None:
            self.load()
        return self._model

    @property
    def vecnormalize(self) -> ObsNormalization | None:
        """The observation statistics (:class:`ObsNormalization`) or None."""
        if self._model is None:
            self.load()
        return self._vecnorm

    def load(self) -> SavedPolicy:
        """Load the model (and its statistics) now; ValueError names a bad file,
        :class:`UntrustedPickleError` a file that unpickles without ``trust``. Returns self."""
        if self._model is not None:
            return self
        if self.backend == "mlp":
            return self._load_mlp()
        if not self.trust:  # SB3 deserialises parts of model.zip with cloudpickle
            raise _untrusted(self.path, "an SB3 model.zip")
        import stable_baselines3

        cls = getattr(stable_baselines3, self.sb3_class or "", None)
        if not (isinstance(cls, type) and hasattr(cls, "load")):
            raise ValueError(f"{self.meta_path}: key 'sb3_class' must name a stable_baselines3 "
                             f"algorithm (PPO, SAC, TD3, ...), got {self.sb3_class!r}")
        try:
            model = cls.load(str(self.path), device="cpu")
        except Exception as exc:  # a corrupt or foreign file can fail in any way: say which
            raise ValueError(f"model {self.path}: cannot load it as an SB3 {self.sb3_class} "
                             f"model ({type(exc).__name__}: {exc})") from exc
        obs, act = _spaces(model)
        for key, want, got in (("observation_shape", self.observation_shape, obs),
                               ("action_shape", self.action_shape, act)):
            if want is not None and tuple(want) != got:
                raise ValueError(f"model {self.path}: its {key.split('_')[0]} shape {got} is not "
                                 f"{self.meta_path.name}'s {key} {list(want)}")
        self.observation_shape, self.action_shape = obs, act
        if self.normalize:
            self._vecnorm = self._load_stats(obs)
        self._model = model
        return self

    def _load_stats(self, obs: tuple) -> ObsNormalization:
        """The observation statistics next to the model: ``vecnormalize.npz``, or the pickled
        ``vecnormalize.pkl`` of an older run (only with ``trust``)."""
        vn, old = self.path.with_name(VECNORM), self.path.with_name(VECNORM_PICKLE)
        src = vn if vn.is_file() else old
        if vn.is_file():
            stats = ObsNormalization.load(vn)
        elif old.is_file():
            if not self.trust:
                raise _untrusted(self.path, f"the pickled statistics {old.name}")
            try:
                with open(old, "rb") as fh:
                    vecnorm = pickle.load(fh)
                stats = ObsNormalization.from_vecnormalize(vecnorm)
            except Exception as exc:
                raise ValueError(f"model {self.path}: cannot load {old} "
                                 f"({type(exc).__name__}: {exc})") from exc
        else:
            raise ValueError(f"model {self.path}: {self.meta_path.name} says normalize=true "
                             f"but neither {vn} nor {old.name} exists")
        if stats.mean.shape != obs:
            raise ValueError(f"model {self.path}: {src.name} holds statistics of shape "
                             f"{stats.mean.shape}, the model's observations are {obs}")
        return stats

    def _load_mlp(self) -> SavedPolicy:
        try:
            with np.load(self.path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:
            raise ValueError(f"model {self.path}: cannot load it as an npz of MLP weights "
                             f"({type(exc).__name__}: {exc})") from exc
        nets = {}
        assert self.networks is not None  # an MLP policy's
        for name, spec in self.networks.items():
            layers: list[tuple[np.ndarray, np.ndarray]] = []
            for i in range(spec.layers):
                where = f"model {self.path}: network {name!r} layer {i}"
                w, b = (arrays.get(f"{name}/{i}/{k}") for k in ("W", "b"))
                if w is None or b is None:
                    raise ValueError(f"{where}: missing weights ({name}/{i}/W, {name}/{i}/b)")
                w, b = _weights(w, f"{name}/{i}/W", where), _weights(b, f"{name}/{i}/b", where)
                if w.ndim != 2 or b.shape != (w.shape[1],) or (
                        layers and w.shape[0] != layers[-1][0].shape[1]):
                    raise ValueError(f"{where}: misshapen weights ({name}/{i}/W {w.shape}, "
                                     f"{name}/{i}/b {b.shape})")
                layers.append((w, b))
            got = ((layers[0][0].shape[0],), (layers[-1][0].shape[1],))
            want = (spec.observation_shape, spec.action_shape)
            if got != want:
                raise ValueError(f"model {self.path}: network {name!r} maps {got[0]} to {got[1]}, "
                                 f"not {self.meta_path.name}'s {want[0]} to {want[1]}")
            nets[name] = layers
        self._model = nets
        return self

    # --- acting --------------------------------------------------------------------------------

    def check_task(self, task: FormationTask) -> None:
        """ValueError unless this policy can drive ``task`` (a FormationTask) in its view."""
        if self.backend == "mlp":
            assert self.networks is not None  # an MLP policy's
            why = _mlp_fit(self.view, {k: (v.observation_shape, v.action_shape)
                                       for k, v in self.networks.items()}, task)
        else:
            obs, act = _spaces(self.model)
            why = _fit(self.view, obs, act, task)
        if why:
            raise ValueError(f"model {self.path}: {why} (trained on {self.task!r})")

    def act_batch(self, task: FormationTask, observations: Sequence[np.ndarray]) -> np.ndarray:
        """Deterministic actions (B, N, 3) in [-1, 1] (zero-padded) of every agent of ``task``
        (a FormationTask the policy fits) from the per-agent observations, a list of N arrays
        (B, obs_dim_i): what :mod:`formation_env.evaluation` calls."""
        if self.backend == "mlp":
            return mlp_act(self.view, self.model, task, observations)
        n = observations[0].shape[0]
        out = np.zeros((n, task.n_agents, 3))
        if self.view == "shared":
            assert self.observation_shape is not None  # an SB3 model.json's
            width = int(self.observation_shape[0])
            obs = np.zeros((n, task.n_agents, width), dtype=np.float32)
            for i, o in enumerate(observations):
                obs[:, i, : o.shape[1]] = o
            a = self.predict(obs.reshape(n * task.n_agents, width)).reshape(n, task.n_agents, -1)
            for i in range(task.n_agents):
                nf = int(task.n_free[i])
                out[:, i, :nf] = a[:, i, :nf]
            return out
        return _spread(self.predict(np.concatenate(observations, axis=-1)), task, out)

    def predict(self, obs: Any) -> np.ndarray:
        """Deterministic action(s) for observation(s) of the model's own shape: one observation
        (``observation_shape``) or a batch (B, ``*observation_shape``); float64 in [-1, 1]."""
        obs = np.asarray(obs, dtype=np.float32)
        if self.backend == "mlp":
            if self.view != "centralized":
                raise ValueError(f"model {self.path}: a {self.view} MLP policy has one network "
                                 "per agent kind: use act() with per-agent observations")
            layers = self.model["team"]
            shape = (layers[0][0].shape[0],)
            if obs.shape[-1:] != shape or obs.ndim > 2:
                raise ValueError(f"model {self.path}: observations must have shape {shape} or a "
                                 f"batch of them {('B', *shape)}, got {obs.shape}")
            return np.clip(mlp_forward(layers, obs).astype(np.float64), -1.0, 1.0)
        shape = self.model.observation_space.shape
        if obs.shape[obs.ndim - len(shape):] != shape or obs.ndim > len(shape) + 1:
            raise ValueError(f"model {self.path}: observations must have shape {shape} or a "
                             f"batch of them {('B', *shape)}, got {obs.shape}")
        if (stats := self.vecnormalize) is not None:
            obs = stats.normalize_obs(obs).astype(np.float32)
        a, _ = self.model.predict(obs, deterministic=True)
        # exactly what FormationGymEnv.step does with a float32 action: float64, clip to [-1, 1]
        return np.clip(np.asarray(a, dtype=np.float32).astype(np.float64), -1.0, 1.0)

    def _agents(self) -> tuple[FormationTask, list[str], list[int], list[int]]:
        """(FormationTask, names, obs dims, action dims) of the training task (built once)."""
        if self._layout is None:
            from .envs.task import FormationTask

            _, cfg = _resolve(self.task, self.env_options)
            t = FormationTask(cfg)
            self._layout = (t, list(t.names), [int(d) for d in t.obs_dims],
                            [int(n) for n in t.n_free])
        return self._layout

    def act(self, observations: Any) -> np.ndarray | dict[str, np.ndarray]:
        """Deterministic actions in [-1, 1].

        ``observations`` is either what the model sees (an array of ``observation_shape``, or a
        batch of them: see :meth:`predict`), or a dict ``{agent: observation}`` of per-agent
        observations as :func:`formation_env.parallel_env` gives them (each of the agent's own
        size; batches (B, obs_dim_i) allowed), which gives a dict ``{agent: action}`` of the
        agents' own sizes. Agents are those of the task trained on.
        """
        if not isinstance(observations, dict):
            return self.predict(observations)
        trained, names, obs_dims, act_dims = self._agents()
        missing = [a for a in names if a not in observations]
        if missing or len(observations) != len(names):
            raise ValueError(f"observations must have one entry per agent {names}; got "
                             f"{sorted(observations)}")
        per = [np.asarray(observations[a], dtype=np.float32) for a in names]
        single = per[0].ndim == 1
        width = (self.observation_shape[0] if self.view == "shared" and self.observation_shape
                 else None)
        for agent, p, d in zip(names, per, obs_dims, strict=True):
            ok = p.ndim == per[0].ndim and p.ndim in (1, 2) and p.shape[:-1] == per[0].shape[:-1]
            # shared: the agent's own observation, or one already padded to the model's width
            if not (ok and (p.shape[-1] == d or (width is not None and p.shape[-1] == width))):
                raise ValueError(f"agent {agent!r}: observation must have shape ({d},) or (B, {d}) "
                                 f"like every other agent's, got {p.shape}")
        per = [p[None] if single else p for p in per]
        n = per[0].shape[0]
        if self.view == "grouped":
            a = self.act_batch(trained, per)
            out = {nm: a[:, i, : act_dims[i]] for i, nm in enumerate(names)}
        elif self.view == "shared":
            assert width is not None  # an SB3 model.json's observation_shape
            padded = np.zeros((n, len(names), width), dtype=np.float32)
            for i, p in enumerate(per):
                padded[:, i, : p.shape[1]] = p
            a = self.predict(padded.reshape(n * len(names), width)).reshape(n, len(names), -1)
            out = {nm: a[:, i, : act_dims[i]] for i, nm in enumerate(names)}
        else:
            a = self.predict(np.concatenate(per, axis=-1))
            k = np.cumsum([0, *act_dims])
            out = {nm: a[:, k[i]:k[i + 1]] for i, nm in enumerate(names)}
        return {nm: (v[0] if single else v) for nm, v in out.items()}

    __call__ = act

    def make_env(self, **overrides: Any) -> FormationGymEnv | FormationParallelEnv:
        """The env the policy was trained on (``overrides`` replace env options): a
        :class:`~formation_env.FormationGymEnv` for the centralized view (``act`` takes its
        observation), a :class:`~formation_env.FormationParallelEnv` for the shared and grouped views
        (``act`` takes its observation dict and pads it)."""
        options = {**self.env_options, **overrides}
        if self.view in ("shared", "grouped"):
            from . import parallel_env

            return parallel_env(self.task, **options)
        from . import FormationGymEnv

        return FormationGymEnv(self.task, **options)
