"""Evaluation harness: run a set of policies on held-out seeds and tabulate how well they form.

A *policy spec* names what drives the env:

- ``zero``: ``action_mode="force"`` with action 0 (no actuation at all);
- ``adaptive``, ``ida-pbc``, ``gradient``, ``pid``, ``adaptive-zoh`` (:data:`ANALYTIC`):
  ``action_mode="residual"``, ``reference=<spec>``, action 0, i.e. the continuous-time
  controller, evaluated inside every integrator stage on the true state: **privileged** (it sees
  more than the agents do), and labelled so in every table;
- ``sampled:<name>`` (``name`` one of those): the same controller as a sampled-data policy
  with the agents' information: ``reference_input="measured"``, computed from each agent's own
  observation (noise, delay, dropout, sensing range) at the control rate and held. ``pid`` and
  ``adaptive-zoh`` (:data:`SAMPLED_DATA`) are designed for that hold at the env's ``dt``;
- ``policy:<name>[@<dt>]``: a distributed policy of :mod:`formation_env.policies` in
  ``action_mode="force"`` (zero-order hold over the control period; with ``@<dt>``: ``dt=<dt>``,
  ``substeps=1``), ``u_max`` = :data:`DISTRIBUTED_U_MAX`;
- ``path/to/run_dir`` (or its ``model.zip`` / ``policy.npz`` / ``model.json``): a saved model
  (:mod:`formation_env.saved`, written by every training script)'s deterministic action, in the
  env it was trained with: the interface options of ``model.json`` (:data:`INTERFACE_OPTIONS`)
  on the evaluation scenario's physics; an SB3 ``model.zip`` unpickles when loaded and needs
  ``trust=True`` (``--trust-pickle``), an MLP ``policy.npz`` does not. A residual model on a
  base that reads the true state (``reference_input="true"``), or one distilled from a
  privileged teacher (``extra.privileged_teacher`` of its ``model.json``), is labelled
  privileged like the analytic controllers (:attr:`formation_env.saved.SavedPolicy.privileged`);
- ``module:function`` (e.g. ``mypkg.policies:make_policy``; dotted attributes allowed): any
  other policy (RLlib, TorchRL, your own). ``module`` is imported and ``function(env)`` (or
  ``function()``, if it takes no argument) is called once per episode, with ``env`` a
  :class:`~formation_env.FormationParallelEnv` of the evaluated scenario (its
  ``possible_agents``, ``observation_space(agent)``, ``action_space(agent)``, ``task``). It
  returns a policy with ``act(observations) -> actions`` or a callable ``f(observations) ->
  actions``: ``observations`` a dict ``{agent: float32 array (obs_dim_i,)}`` exactly as the
  ParallelEnv gives them, ``actions`` a dict ``{agent: array (n_i,)}`` in [-1, 1] (checked,
  clipped as the envs clip). Load heavy state (checkpoints) once, e.g. with
  ``functools.cache``. The policy runs on the scenario's options plus, if ``function`` has an
  ``interface`` attribute, those interface options (e.g. ``make_policy.interface =
  {"action_mode": "residual", "obs_u_ref": True}``). A saved SB3 model is one too:
  ``formation_env.saved.load_policy(path).act`` takes and gives such dicts.

Every policy runs on the same scenario options and the same seeds; seed s gives exactly the
episode of ``env.reset(seed=s)`` (the M episodes are integrated as one batch of the batch-first
:class:`~formation_env.envs.task.FormationTask`). Held-out seeds start at
:data:`EVAL_SEED_START`; training scripts use seeds below it.

Metrics per episode (e_k = ||z_k|| - d_k, T = max_steps * dt):

- ``final_rms``: sqrt(mean_k e_k^2) at the end (m); ``final_max``: max_k ``|e_k|`` at the end (m);
- ``settling``: 2% settling time of max_k ``|e_k|(t)``, the first time after which it stays below
  2% of its largest value (s); an episode that never settles counts as T (censored);
- ``energy``: integral of ||u||^2 over the episode, all agents, actuated force (N^2 s);
- ``peak_lambda``: max over time and agents of the constraint force ``|lambda_i|`` (N);
- ``success``: final_max < tol and no collision / non-finite state.

``results.csv`` ends with each row's ``information`` (:data:`INFORMATION`): ``privileged``,
``agents`` or ``none``.

Each is reported as the mean over seeds with a 95% interval (Student t for means, Wilson for the
success rate). Heavy dependencies (torch/SB3, matplotlib) are imported only when needed.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .core.checks import MAX_OPTION_DEPTH, nesting_depth, short_repr
from .saved import INTERFACE_OPTIONS, privileged_base  # how a learned policy acts, observes
from .task_registry import get_task

EVAL_SEED_START = 10_000
"""First held-out evaluation seed; training uses seeds below it."""

METRICS = ("success", "final_rms", "final_max", "settling", "return", "energy", "peak_lambda")
METRIC_LABELS = {
    "success": "success",
    "final_rms": "final RMS err (m)",
    "final_max": "final max err (m)",
    "settling": "2% settling (s)",
    "return": "episode return",
    "energy": "∫‖u‖² dt (N² s)",
    "peak_lambda": "peak |λ| (N)",
}
ANALYTIC = ("adaptive", "ida-pbc", "gradient", "pid", "adaptive-zoh")
"""The analytic controllers of the evaluation specs (each as ``<name>``, privileged, and as
``sampled:<name>``): the paper's laws and the two sampled-data designs for the control period
(:data:`SAMPLED_DATA`)."""
SAMPLED_DATA = ("pid", "adaptive-zoh")
"""The controllers designed for the zero-order hold at the env's ``dt``
(:class:`~formation_env.core.controllers.Pid`,
:class:`~formation_env.core.controllers.AdaptiveZoh`); their plain names run their
continuous-time form on the true state (privileged), like the paper's laws."""


def scenario_options(name: str) -> tuple[str, dict]:
    """(env scenario, extra options) of a task of :mod:`formation_env.task_registry`: the task
    name and no options (the env applies the task's own defaults); ``ValueError`` for an unknown task."""
    return get_task(name).name, {}


DEFAULT_TASK = "paper_tetrahedron"
"""The task of ``formation-env evaluate`` and ``replay`` when none is given and no saved model
names its training task."""


def is_builtin_spec(spec: str) -> bool:
    """Whether a policy spec is one of the built-in forms (``zero``, :data:`ANALYTIC`,
    ``sampled:<name>``, ``policy:<name>[@<dt>]``), which :func:`make_runner` reads before any
    path: a file or directory of that name is not a saved model."""
    return spec == "zero" or spec in ANALYTIC or spec.startswith(("sampled:", "policy:"))


def _looks_saved(spec: str) -> bool:
    path = Path(spec)
    return path.suffix in (".zip", ".json", ".npz") or path.is_dir()


def is_saved_model_spec(spec: str) -> bool:
    """Whether a policy spec names a saved model (a run directory, ``.zip``, ``.json``,
    ``.npz``), as :func:`make_runner` reads it: the built-in specs (:func:`is_builtin_spec`)
    come first, so a directory named ``adaptive`` or ``sampled:pid`` is not one."""
    return not is_builtin_spec(spec) and _looks_saved(spec)


def saved_model_tasks(policies) -> dict[str, str]:
    """The training tasks of the saved models among the policy specs (read from their
    ``model.json``), each with the first spec trained on it: ``{task: spec}``, in the order of
    ``policies`` (empty if there is no saved model).

    Raises
    ------
    EvalInputError
        ``argument="policies"``: a model's ``model.json`` is bad (names the file).
    """
    from .saved import load_policy

    tasks: dict[str, str] = {}
    for spec in policies:
        if isinstance(spec, str) and spec and is_saved_model_spec(spec):
            try:
                tasks.setdefault(load_policy(spec).task, spec)
            except ValueError as exc:
                raise EvalInputError("policies", str(exc)) from None
    return tasks


def saved_model_task(policies) -> str | None:
    """The training task of the saved models among the policy specs (read from their
    ``model.json``), or None if there is none.

    Raises
    ------
    EvalInputError
        ``argument="policies"``: a model's ``model.json`` is bad (names the file);
        ``argument="scenario"``: the saved models were trained on different tasks (then a
        task must be given).
    """
    tasks = saved_model_tasks(policies)
    if len(tasks) > 1:
        raise EvalInputError("scenario", "the saved models were trained on different tasks ("
                             + ", ".join(f"{spec}: {t}" for t, spec in tasks.items())
                             + "): give the task to evaluate them on")
    return next(iter(tasks), None)


MAX_EVAL_SEED = 2**63 - 1
"""The largest seed of an evaluation (its seeds are held as int64)."""


def eval_seeds(n: int, start: int = EVAL_SEED_START) -> list[int]:
    """The held-out seeds ``start, ..., start + n - 1``."""
    if n < 1:
        raise ValueError(f"the number of seeds must be >= 1, got {n}")
    if start < 0:
        raise ValueError(f"seeds must be >= 0, got a first seed of {start}")
    if start + n - 1 > MAX_EVAL_SEED:
        raise ValueError(f"seeds must be <= 2**63 - 1, got {n} seeds from {start}")
    return list(range(start, start + n))


# --- policies ----------------------------------------------------------------------------------

PRIVILEGED = "privileged: acts on the true state inside every integrator stage"
"""The note of the continuous-time analytic controllers, wherever results are reported."""

PRIVILEGED_TEACHER = "privileged: trained to imitate a teacher that acts on the true state"
"""The note of a saved policy distilled from a privileged teacher (``extra.privileged_teacher``
of its ``model.json``): it acts on the agents' observations, but what it learned came from
the true state."""

INFORMATION = ("privileged", "agents", "none")
"""What a policy acts on, the ``information`` column of ``results.csv``: ``privileged`` (the
true state: the analytic controllers by their plain names, a residual policy whose base reads
the true state, a policy distilled from a privileged teacher), ``agents`` (the agents'
observations only) or ``none`` (``zero``: no input)."""

DISTRIBUTED_U_MAX = 2000.0
"""Action scale (N) of ``policy:<name>@<dt>`` runs: large, so that only ``u_sat`` limits them."""


class Runner:
    """What drives one evaluation: env options and a batched ``act``.

    ``options`` are the full env options (scenario options + the policy's own); ``act(task,
    observations)`` maps the per-agent observations (a list of N arrays (B, obs_dim_i)) to actions
    (B, N, 3) in [-1, 1], zero-padded.
    """

    kind = "constant"
    information = "agents"
    """What this runner acts on, one of :data:`INFORMATION`."""
    integrator = ""
    """How this runner's env integrates (:func:`integrator_label`; set by
    :func:`plan_evaluation`, which builds that env)."""

    def __init__(self, label: str, spec: str, options: dict, note: str = ""):
        self.label, self.spec, self.options, self.note = label, spec, options, note
        if privileged_base(options):
            self.mark_privileged(PRIVILEGED)

    def mark_privileged(self, why: str) -> None:
        """Label this runner privileged, with ``why`` first in its note (once)."""
        self.information = "privileged"
        if why not in self.note:
            self.note = "; ".join(n for n in (why, self.note) if n)

    @property
    def privileged(self) -> bool:
        """Whether this runner uses the true state (:data:`INFORMATION`)."""
        return self.information == "privileged"

    def reset(self, task, n: int) -> None:
        """Start n episodes."""

    def check(self, task) -> None:
        """Raise ValueError if this runner cannot drive ``task`` (checked before any rollout)."""

    def act(self, task, observations: list[np.ndarray]) -> np.ndarray:
        n = observations[0].shape[0]
        return np.zeros((n, task.n_agents, 3))


class DistributedRunner(Runner):
    """One :mod:`formation_env.policies` instance per episode (each agent acts on its own obs)."""

    kind = "distributed"

    def __init__(self, label, spec, options, name):
        super().__init__(label, spec, options)
        self.name = name

    def reset(self, task, n):
        from .policies import make_policy

        self.policies = [make_policy(self.name, task) for _ in range(n)]

    def act(self, task, observations):
        n = observations[0].shape[0]
        out = np.zeros((n, task.n_agents, 3))
        for b, pol in enumerate(self.policies):
            acts = pol.act({nm: observations[i][b] for i, nm in enumerate(task.names)})
            for i, nm in enumerate(task.names):
                out[b, i, : int(task.n_free[i])] = acts[nm]
        return out


class SavedRunner(Runner):
    """A saved policy (:mod:`formation_env.saved`: an SB3 ``model.zip`` or an MLP ``policy.npz``,
    with its ``model.json``)."""

    kind = "saved"

    def __init__(self, label, spec, options, policy, note: str = ""):
        super().__init__(label, spec, options, note)
        self.policy = policy
        self.path = policy.path
        if policy.privileged == "privileged teacher":
            self.mark_privileged(PRIVILEGED_TEACHER)

    @property
    def meta(self) -> dict:
        """The model's ``model.json`` (converted to the current format)."""
        return self.policy.meta

    def _load(self):
        """Load the model (and its observation statistics); ValueError names a bad file."""
        self.policy.load()

    def check(self, task) -> None:
        """The policy fits ``task`` and acts finitely on a sampled episode's observations."""
        self.policy.check_task(task)
        self.act(task, task.observe(task.sample(_check_rng(), 1), None))

    def act(self, task, observations):
        return finite_actions(self.spec, task, self.policy.act_batch(task, observations))


class PolicyError(ValueError):
    """A policy of the user's (``module:function`` or a saved one) failed while it was being
    evaluated: its factory or ``act`` raised, or it returned a bad (e.g. non-finite) action. The
    message names the policy spec."""


def finite_actions(spec: str, task, out: np.ndarray) -> np.ndarray:
    """``out`` (actions (B, N, 3) of policy ``spec`` on ``task``); :class:`PolicyError` naming the
    policy and the agent if one is not finite (a NaN action would end every episode as a
    collision, silently)."""
    if not np.isfinite(out).all():
        b, i = (int(x) for x in np.argwhere(~np.isfinite(out))[0][:2])
        raise PolicyError(f"policy {spec!r}: agent {task.names[i]!r} got a non-finite "
                          f"action {out[b, i, :int(task.n_free[i])].tolist()}")
    return out


def _check_rng():
    """The generator of the observations a policy is checked on: the first held-out seed's."""
    from gymnasium.utils import seeding

    return seeding.np_random(EVAL_SEED_START)[0]


CALLABLE_SPEC = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
"""``module:function`` (dotted names on both sides): a policy factory to import."""


class CallableRunner(DistributedRunner):
    """A policy made by an importable factory ``module:function`` (see the module docstring).

    Driven like :class:`DistributedRunner`: one policy per episode, each agent's observation
    in, each agent's action out; the actions are checked (one per agent, of its own size,
    finite) and clipped to [-1, 1] as the envs clip them.
    """

    kind = "callable"

    def __init__(self, label, spec, options, factory):
        Runner.__init__(self, label, spec, options)
        self.factory = factory

    def _env(self, task):
        """The ParallelEnv handed to the factory: the evaluated task with this runner's options."""
        from dataclasses import fields

        from .envs import FormationParallelEnv

        cfg = task.config
        return FormationParallelEnv(cfg.scenario, **{f.name: getattr(cfg, f.name)
                                                     for f in fields(cfg) if f.name != "scenario"})

    def _make(self, env):
        try:
            pol = self.factory(env) if _takes_argument(self.factory) else self.factory()
        except Exception as exc:  # the user's code: say whose, in one line
            raise PolicyError(f"policy {self.spec!r}: the factory raised "
                              f"{type(exc).__name__}: {exc}") from exc
        act = getattr(pol, "act", None)
        if callable(act):
            return pol
        if callable(pol):
            from types import SimpleNamespace

            return SimpleNamespace(act=pol)
        raise PolicyError(f"policy {self.spec!r}: the factory must return a policy with "
                          f"act(observations) -> actions, or a callable; got "
                          f"{type(pol).__name__}")

    def reset(self, task, n):
        env = self._env(task)
        self.policies = [self._make(env) for _ in range(n)]

    def check(self, task) -> None:
        """Make one policy and act once on a sampled episode's observations."""
        obs = task.observe(task.sample(_check_rng(), 1), None)
        self.policies = [self._make(self._env(task))]
        self.act(task, obs)

    def act(self, task, observations):
        from .envs.parallel import pack_actions

        n = observations[0].shape[0]
        out = np.zeros((n, task.n_agents, 3))
        for b, pol in enumerate(self.policies):
            try:
                acts = pol.act({nm: observations[i][b] for i, nm in enumerate(task.names)})
            except Exception as exc:  # the user's code: say whose, in one line
                raise PolicyError(f"policy {self.spec!r}: act raised {type(exc).__name__}: "
                                  f"{exc}") from exc
            try:
                out[b] = pack_actions(acts, task)[0]
            except ValueError as exc:
                raise PolicyError(f"policy {self.spec!r}: {exc}") from None
        return np.clip(finite_actions(self.spec, task, out), -1.0, 1.0)


def _takes_argument(fn) -> bool:
    """Whether ``fn`` can be called with one positional argument (else: with none)."""
    import inspect

    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):  # a builtin without a signature: try the documented form
        return True
    try:
        sig.bind(None)
    except TypeError:
        return False
    return True


def _import_factory(spec: str):
    """The object named by ``module:attr.attr`` (ValueError naming what is missing)."""
    import importlib

    module_name, _, attrs = spec.partition(":")
    try:
        obj = importlib.import_module(module_name)
    except Exception as exc:  # ImportError, or any error of the module's own code
        raise ValueError(f"policy spec {spec!r}: cannot import module {module_name!r} "
                         f"({type(exc).__name__}: {exc})") from None
    for name in attrs.split("."):
        if not hasattr(obj, name):
            raise ValueError(f"policy spec {spec!r}: module {module_name!r} has no attribute "
                             f"{attrs!r}")
        obj = getattr(obj, name)
    if not callable(obj):
        raise ValueError(f"policy spec {spec!r}: {attrs!r} is not callable (expected a factory "
                         f"returning a policy)")
    return obj


def _callable_runner(spec: str, base: dict, label: str | None) -> CallableRunner:
    factory = _import_factory(spec)
    interface = getattr(factory, "interface", None) or {}
    if not isinstance(interface, dict):
        raise ValueError(f"policy spec {spec!r}: its 'interface' attribute must be a dict of env "
                         f"options, got {type(interface).__name__}")
    bad = sorted(k for k in interface if k not in INTERFACE_OPTIONS)
    if bad:
        raise ValueError(f"policy spec {spec!r}: interface options {bad} are not among "
                         f"{list(INTERFACE_OPTIONS)} (the physics comes from the scenario)")
    return CallableRunner(label or spec.rpartition(":")[2], spec, {**base, **interface}, factory)


def _differs(policy, eval_scenario: str | None, base: dict) -> list[str]:
    """Env options (physics, not interface) in which the evaluation differs from training."""
    from .envs.task import EnvConfig

    skip = {*INTERFACE_OPTIONS, *policy.interface, "max_steps", "backend", "render_mode",
            "scenario", "on_invalid_action"}
    try:
        trained = EnvConfig.make(policy.task, **policy.env_options)
        evaluated = EnvConfig.make(eval_scenario or policy.task, **base)
    except (ValueError, TypeError):  # reported by plan_evaluation, with the argument
        return []
    return sorted(k for k in EnvConfig.__dataclass_fields__
                  if k not in skip and _norm(getattr(trained, k)) != _norm(getattr(evaluated, k)))


def make_runner(spec: str, scenario_opts: dict, label: str | None = None,
                scenario: str | None = None, trust: bool = False) -> Runner:
    """The :class:`Runner` of a policy spec (see the module docstring) on a scenario's options.

    ``scenario`` (the evaluated task) only serves the note of a saved model that was trained on
    different physics (default: the task it was trained on). ``trust``: a saved model whose
    files unpickle (SB3) may be loaded (:func:`formation_env.saved.load_policy`).
    """
    base = {k: v for k, v in scenario_opts.items()}
    if spec == "zero":
        r = Runner(label or "zero", spec, {**base, "action_mode": "force"})
        r.information = "none"
        return r
    if spec in ANALYTIC:
        return Runner(label or spec, spec, {**base, "action_mode": "residual", "reference": spec,
                                            "reference_input": "true"})
    if spec.startswith("sampled:"):
        name = spec[len("sampled:"):]
        if name not in ANALYTIC:
            raise ValueError(f"policy spec {spec!r}: name must be one of {ANALYTIC}")
        return Runner(label or f"{name} (sampled)", spec,
                      {**base, "action_mode": "residual", "reference": name,
                       "reference_input": "measured"},
                      "sampled at the control rate from the agents' observations")
    if spec.startswith("policy:"):
        name, at, dt = spec[len("policy:"):].partition("@")
        from .policies import POLICIES

        if name not in POLICIES:
            raise ValueError(f"policy spec {spec!r}: name must be one of {sorted(POLICIES)}")
        if at and not dt:
            raise ValueError(f"policy spec {spec!r}: give the control period after '@' (s), "
                             f"or leave out the '@'")
        opts = {**base, "action_mode": "force", "u_max": DISTRIBUTED_U_MAX}
        if dt:
            try:
                opts.update(dt=float(dt), substeps=1)
            except ValueError:
                raise ValueError(f"policy spec {spec!r}: dt must be a number, got {dt!r}") from None
        return DistributedRunner(label or spec[len("policy:"):], spec, opts, name)
    if _looks_saved(spec):
        from .saved import load_policy

        policy = load_policy(Path(spec), trust=trust)  # checks model.json: names the file
        policy.load()  # a missing or corrupt file fails here, before any rollout
        differs = _differs(policy, scenario, base)
        return SavedRunner(label or policy.algo, spec, {**base, **policy.interface}, policy,
                           f"trained with different {', '.join(differs)}" if differs else "")
    if CALLABLE_SPEC.fullmatch(spec):
        return _callable_runner(spec, base, label)
    raise ValueError(
        f"unknown policy spec {spec!r}: use zero, {', '.join(ANALYTIC)}, sampled:<name> (name "
        f"one of {', '.join(ANALYTIC)}), policy:<name>[@<dt>], module:function (a policy "
        "factory) or the path of a saved model (its run directory, "
        "or a .zip with a .json next to it)"
    )


def _norm(x):
    return list(x) if isinstance(x, tuple) else x


INTEGRATOR_OPTIONS = ("method", "substeps", "dt")
"""The env options that decide how a control period is integrated (and how long it is)."""


def trained_integrator(paths) -> dict:
    """The integrator options (:data:`INTEGRATOR_OPTIONS`) that the saved models at ``paths``
    (run directories or model files) all recorded in their ``model.json``, when they agree:
    pass them as ``options`` to evaluate analytic controllers the way those models were
    trained and are evaluated (with ``t_final=task_horizon(task)``: a ``dt`` of their own would
    otherwise change the default horizon, ``max_steps * dt``). ``{}`` when there are no paths,
    or they differ, or one does not record them all."""
    from .saved import load_policy

    settings = {tuple(load_policy(p).interface.get(k) for k in INTEGRATOR_OPTIONS)
                for p in paths}
    if len(settings) != 1:
        return {}
    setting = settings.pop()
    return {} if None in setting else dict(zip(INTEGRATOR_OPTIONS, setting, strict=True))


def task_horizon(scenario: str) -> float:
    """The default evaluation horizon of a named scenario, s: its ``max_steps * dt`` (what
    :func:`plan_evaluation` takes without ``t_final`` and without options)."""
    from .envs.task import EnvConfig

    env_scenario, opts = scenario_options(scenario)
    cfg = EnvConfig.make(env_scenario, **opts)
    return float(cfg.max_steps * cfg.dt)


def integrator_label(cfg) -> str:
    """How an env of config ``cfg`` integrates a control period: the method, the substeps and
    the step h, e.g. ``"rk4 x3, h 16.7 ms"``."""
    return f"{cfg.method} x{cfg.substeps}, h {1e3 * cfg.dt / cfg.substeps:.3g} ms"


def read_model_meta(meta_path: Path) -> dict:
    """Read and check a saved model's ``model.json`` (:func:`formation_env.saved.read_meta`)."""
    from .saved import read_meta

    return read_meta(meta_path)


def _finite(v) -> bool:
    if isinstance(v, float | np.floating):
        return math.isfinite(v)
    if isinstance(v, list | tuple):
        return all(_finite(x) for x in v)
    return True


def check_option(env_scenario: str, base: dict, key: str, value) -> None:
    """Raise ValueError/TypeError unless env option ``key=value`` is valid on top of ``base``."""
    from .envs.task import EnvConfig

    if not _finite(value):
        raise ValueError(f"{key} must be finite, got {value!r}")
    EnvConfig.make(env_scenario, **{**base, key: value})


# --- rollouts ----------------------------------------------------------------------------------


@dataclass
class Episodes:
    """Per-episode results of one policy on M seeds (arrays over seeds unless noted)."""

    label: str
    seeds: np.ndarray
    t: np.ndarray  # (S+1,) s
    max_err: np.ndarray  # (S+1, M) max_k |e_k|, m (held after a termination)
    rms_err: np.ndarray  # (S+1, M) sqrt(mean_k e_k^2), m
    q_first: np.ndarray  # (S+1, N, 3) positions of the first seed
    reason: list  # termination reason per seed (None, "collision", "non_finite", "time_limit")
    metrics: dict = field(default_factory=dict)  # name -> (M,) array


_TASKS: dict = {}
_TASKS_MAX = 32


def _task(cfg):
    """The FormationTask of an EnvConfig, built once per config (building one validates the
    scenario and sets up its sparse structure: milliseconds, the cost of a whole compiled
    rollout of one episode). A task holds no episode state (that is in its batches)."""
    from .envs.task import FormationTask

    try:
        task = _TASKS.get(cfg)
    except TypeError:  # an unhashable option value
        return FormationTask(cfg)
    if task is None:
        if len(_TASKS) >= _TASKS_MAX:
            _TASKS.clear()
        task = _TASKS[cfg] = FormationTask(cfg)
    return task


def start_episodes(runner: Runner, scenario: str, seeds, t_final: float):
    """``(task, episodes, summary, dt, n_steps)``: the episodes of ``runner`` on ``scenario``
    from ``reset(seed=s)`` for every seed (the stepper of the vector envs, one batch), reset, with
    ``max_steps`` the control periods of ``t_final`` s, and ``runner`` reset for them."""
    from .envs.batched import BatchedEpisodes
    from .envs.task import EnvConfig

    opts = dict(runner.options)
    dt = float(EnvConfig.make(scenario, **opts).dt)
    n_steps = int(round(t_final / dt))
    opts["max_steps"] = n_steps
    task = _task(EnvConfig.make(scenario, **opts))
    episodes = BatchedEpisodes(task, len(seeds))
    episodes.seed([int(s) for s in seeds])
    summary = episodes.reset()
    runner.reset(task, len(seeds))
    return task, episodes, summary, dt, n_steps


def split_observations(task, obs) -> list:
    """The batch's flat observations (B, total) as the per-agent list runners act on."""
    return [obs[:, o:o + d] for o, d in zip(task.obs_off, task.obs_dims, strict=True)]


def rollout(runner: Runner, scenario: str, seeds, t_final: float, tol: float = 0.05,
            progress: bool = False, compiled: bool | None = None) -> Episodes:
    """Run ``runner`` on every seed (one batch) for ``t_final`` s and compute the metrics.

    Seed s reproduces ``env.reset(seed=s)`` of the env with ``runner.options`` exactly: its
    initial state and parameters come from ``np_random(s)``, and so does its sensor noise.

    ``compiled``: run the whole episode in one compiled call
    (:func:`~formation_env.compiled.period.rollout_periods`, the same numbers bit for bit) when
    :func:`compiled_rollout_ok` (a constant zero action on the fused compiled period, nothing on
    the step that needs Python); ``None`` (default) does so whenever it can, ``False`` always
    steps the batch from Python, ``True`` raises ``ValueError`` when it cannot.
    """
    seeds = np.asarray(list(seeds), dtype=int)
    task, episodes, summary, dt, n_steps = start_episodes(runner, scenario, seeds, t_final)
    m = len(seeds)
    max_err = np.empty((n_steps + 1, m))
    rms_err = np.empty((n_steps + 1, m))
    q_first = np.empty((n_steps + 1, task.n_agents, 3))
    e = summary.err
    max_err[0], rms_err[0] = np.abs(e).max(-1), np.sqrt((e * e).mean(-1))
    q_first[0] = episodes.batch.q[0]
    alive = np.ones(m, dtype=bool)
    reason = np.zeros(m, dtype=int)
    peak_lam = np.zeros(m)
    effort = np.zeros(m)
    ep_return = np.zeros(m)
    obs = split_observations(task, summary.obs)
    fast = compiled is not False and compiled_rollout_ok(task, runner)
    if compiled and not fast:
        raise ValueError(f"rollout(compiled=True): {runner.label!r} on {scenario!r} cannot run "
                         "as one compiled call (see compiled_rollout_ok)")
    steps = range(n_steps)
    if fast:  # the whole loop below in one compiled call, the same numbers
        max_err, rms_err, q_first, reason, peak_lam, effort, ep_return = _compiled_periods(
            task, episodes, max_err[0], rms_err[0], q_first[0], n_steps)
        steps = ()
    elif progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc=runner.label, unit="step", leave=False)
    for k in steps:
        # ended episodes keep stepping (their values are held): one batch, no per-seed Python
        tr = episodes.step(runner.act(task, obs))
        b, e = episodes.batch, tr.summary.err
        now_max, now_rms = np.abs(e).max(-1), np.sqrt((e * e).mean(-1))
        max_err[k + 1] = np.where(alive, now_max, max_err[k])
        rms_err[k + 1] = np.where(alive, now_rms, rms_err[k])
        q_first[k + 1] = b.q[0] if alive[0] else q_first[k]
        peak_lam = np.where(alive, np.maximum(peak_lam, np.abs(tr.lam).max(-1)), peak_lam)
        effort = np.where(alive, b.acc[:, 2], effort)
        ep_return += np.where(alive, tr.rewards.mean(-1), 0.0)  # the env's (team-mean) reward
        reason = np.where(alive, tr.reason, reason)
        alive &= ~(tr.terminated | tr.truncated)
        if not alive.any():  # every episode has ended: hold the last values
            max_err[k + 2:], rms_err[k + 2:], q_first[k + 2:] = max_err[k + 1], rms_err[k + 1], \
                q_first[k + 1]
            break
        obs = split_observations(task, tr.summary.obs)
    t = dt * np.arange(n_steps + 1)
    from .envs.task import REASONS

    reasons = [REASONS[int(r)] for r in reason]
    failed = np.array([r in ("collision", "non_finite") for r in reasons])
    settle = settling_times(t, max_err, 0.02)
    settle = np.where(failed | ~np.isfinite(settle), t[-1], settle)
    metrics = {
        "success": ((max_err[-1] < tol) & ~failed).astype(float),
        "final_rms": rms_err[-1],
        "final_max": max_err[-1],
        "settling": settle,
        "return": ep_return,
        "energy": effort,
        "peak_lambda": peak_lam,
    }
    return Episodes(runner.label, seeds, t, max_err, rms_err, q_first, reasons, metrics)


def compiled_rollout_ok(task, runner: Runner) -> bool:
    """Whether :func:`rollout` can run ``runner`` on ``task`` as one compiled call: the fused
    compiled period (:class:`~formation_env.compiled.dispatch.CompiledPeriod`, which also scores the
    default reward), a constant zero action (the plain :class:`Runner`: ``zero`` and the
    privileged analytic controllers) and nothing on the step that needs Python (no sensor
    randomness, action delay, actuator lag, optional observation blocks, sensing model or
    sampled reference), at most :data:`~formation_env.compiled.reduce.PAIRWISE_BLOCK` agents."""
    from .compiled.reduce import PAIRWISE_BLOCK

    cfg = task.config
    return bool(
        getattr(task, "_fused", False) and type(runner).act is Runner.act
        and runner.kind == "constant" and task._period_call.scored and cfg.reward == "bounded"
        and not cfg.local_ratio and not cfg.effort_coef and not task.needs_rng
        and not cfg.act_delay and cfg.actuator_tau == 0 and not task._optional
        and not task.measured and not task._senses and cfg.reference_input == "true"
        and task.n_agents <= PAIRWISE_BLOCK and task._n_edges <= PAIRWISE_BLOCK)


def _compiled_periods(task, episodes, max_err0, rms_err0, q_first0, n_steps: int):
    """The loop of :func:`rollout` as one compiled call (threads claiming chunks of episodes for
    large batches): ``(max_err, rms_err, q_first, reason, peak_lambda, effort, return)`` with the
    Python loop's bits (see :func:`~formation_env.compiled.period.rollout_periods`)."""
    from .compiled.dispatch import CLAIM_CHUNK
    from .compiled.threads import PARALLEL_MIN_BATCH, n_threads, run_claimed
    from .envs.rewards import R_MIN

    b = episodes.batch
    m, n = b.q.shape[:2]
    # the action is zero at every period: its force (frames turned) is that of every period
    u_ext = np.ascontiguousarray(task.action_to_force(np.zeros((m, n, 3)), b))
    nv, nr, cy, sy = task._kernel_inputs(b, None)
    max_err = np.empty((m, n_steps + 1))  # episode-major: each chunk writes its own rows
    rms_err = np.empty((m, n_steps + 1))
    max_err[:, 0], rms_err[:, 0] = max_err0, rms_err0
    q_first = np.empty((n_steps + 1, n, 3))
    q_first[0] = q_first0
    reason = np.zeros(m, dtype=np.int64)
    peak_lam, effort, ep_return = np.zeros(m), np.zeros(m), np.zeros(m)
    alive = np.ones(m, dtype=bool)
    per_episode = (b.q, b.p, b.theta, b.acc, b.steps, u_ext, b.m, b.c, cy, sy, b.u_lag, nv, nr,
                   max_err, rms_err, peak_lam, effort, ep_return, reason, alive)
    call = task._period_call
    if m < PARALLEL_MIN_BATCH or n_threads() <= 1:
        call.kernels_for(m)[1](*per_episode, q_first, True, n_steps, task.obs_total, R_MIN,
                               *call.plan)
    else:  # the threads claim chunks of episodes until none is left
        run_claimed(call.claimed_for(m)[1], CLAIM_CHUNK,
                    (*per_episode, q_first, n_steps, task.obs_total, R_MIN, *call.plan))
    return (np.ascontiguousarray(max_err.T), np.ascontiguousarray(rms_err.T), q_first, reason,
            peak_lam, effort, ep_return)


def settling_times(t: np.ndarray, signals: np.ndarray, frac: float = 0.01) -> np.ndarray:
    """:func:`formation_env.core.simulate.settling_time` of every column of ``signals`` (S, M)
    at once (the same values: the first time after which ``|signal|`` stays below ``frac`` times
    its maximum; ``inf`` if it never settles)."""
    s = np.abs(np.asarray(signals, dtype=float)).reshape(len(t), -1)
    above = s > frac * s.max(axis=0)
    any_above = above.any(axis=0)
    last = len(t) - 1 - np.argmax(above[::-1], axis=0)  # last index above the threshold
    out = np.where(last == len(t) - 1, np.inf, np.asarray(t, dtype=float)[np.minimum(
        last + 1, len(t) - 1)])
    return np.where(any_above, out, float(t[0]))


# --- statistics, tables ------------------------------------------------------------------------


def mean_ci(x: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and a ``level`` Student-t interval ``(mean, lo, hi)``."""
    from scipy import stats

    x = np.asarray(x, dtype=float)
    mu = float(x.mean())
    if x.size < 2 or np.ptp(x) <= 1e-12 * abs(mu):
        return mu, mu, mu
    half = float(stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return mu, mu - half, mu + half


def wilson(k: float, n: int, level: float = 0.95) -> tuple[float, float, float]:
    """Success rate k/n and its Wilson score interval ``(rate, lo, hi)``."""
    from scipy import stats

    z = float(stats.norm.ppf(0.5 + level / 2))
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # (at k = 0 or k = n the bound is p itself; clamp the rounding)
    return p, min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def summarize(ep: Episodes) -> dict:
    """``{metric: (mean, lo, hi)}`` plus the counts ``n``, ``settled``, ``collisions`` (episodes
    ended by two agents closer than ``collision_dist``) and ``diverged`` (ended by a non-finite or
    escaping state, reason ``non_finite``: not a collision)."""
    out = {}
    for name in METRICS:
        x = ep.metrics[name]
        out[name] = wilson(float(x.sum()), x.size) if name == "success" else mean_ci(x)
    out["n"] = len(ep.seeds)
    out["settled"] = int(np.sum(ep.metrics["settling"] < ep.t[-1]))
    out["collisions"] = sum(r == "collision" for r in ep.reason)
    out["diverged"] = sum(r == "non_finite" for r in ep.reason)
    return out


def _fmt(v: float) -> str:
    if v == 0 or not math.isfinite(v):
        return f"{v:g}"
    a = abs(v)
    if a >= 100:
        return f"{v:.0f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3g}" if a >= 1e-3 else f"{v:.2e}"


def _cell(name: str, stat) -> str:
    mu, lo, hi = stat
    if name == "success":
        return f"{100 * mu:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
    if lo == hi:
        return _fmt(mu)
    return f"{_fmt(mu)} ± {_fmt((hi - lo) / 2)}"


RESULT_FILES = ("results.md", "results.csv", "episodes.csv")
"""The tables :meth:`EvalResult.write` writes to its directory."""

PLOT_FILES = ("error_vs_time.png", "trajectories.png")
"""The plots :func:`plot` writes to its directory."""


def output_files(out_dir: str | Path, plots: bool = True) -> list[Path]:
    """The files :meth:`EvalResult.write` writes to ``out_dir``."""
    return [Path(out_dir) / name for name in (*RESULT_FILES, *(PLOT_FILES if plots else ()))]


@dataclass
class EvalResult:
    """Everything an evaluation produced."""

    scenario: str
    env_scenario: str
    options: dict
    seeds: list
    tol: float
    t_final: float
    episodes: list  # of Episodes, one per policy
    runners: list  # of Runner
    summaries: list = field(default_factory=list)
    files: list = field(default_factory=list)
    command: str | None = None

    def markdown(self) -> str:
        """The results as a markdown table with a header that says how they were made."""
        head = [METRIC_LABELS[n] for n in METRICS]
        lines = [
            f"### Evaluation on `{self.scenario}`: {len(self.seeds)} held-out seeds "
            f"({self.seeds[0]}..{self.seeds[-1]}), T = {self.t_final:g} s",
            "",
        ]
        if self.command:
            lines += [f"Command: `{self.command}`", ""]
        opts = ", ".join(f"{k}={v}" for k, v in sorted(self.options.items())) or "defaults"
        lines += [f"Scenario: env `{self.env_scenario}` with {opts}.", ""]
        lines += ["| policy | integrator | " + " | ".join(head) + " | settled | collisions | diverged |",
                  "|---" * (len(head) + 5) + "|"]
        for r, s in zip(self.runners, self.summaries, strict=True):
            cells = [_cell(n, s[n]) for n in METRICS]
            lines.append(f"| {r.label} | {r.integrator or '-'} | " + " | ".join(cells)
                         + f" | {s['settled']}/{s['n']} | {s['collisions']} | {s['diverged']} |")
        lines += [
            "",
            f"Mean ± half-width of the 95% Student-t interval over seeds (success: rate and 95% "
            f"Wilson interval). Success: final max |e_k| < {self.tol:g} m and no collision or "
            f"divergence. Collisions: episodes ended by two agents closer than collision_dist; "
            f"diverged: ended by a non-finite or escaping state (|q|, |p| or |theta| > 1e6). "
            f"Settling: 2% settling time of max_k |e_k|(t) (relative to its peak); an episode that "
            f"never settles, or fails, counts as T = {self.t_final:g} s. Episode return: the "
            f"sum of the env's reward (mean over agents) up to the episode's end, with the "
            f"reward of the evaluated env ({self.options.get('reward', 'bounded')}). "
            "∫‖u‖² dt: actuated force "
            "of all agents. The analytic controllers by their plain names run in continuous "
            "time on the true state (inside the integrator, residual mode with zero residual): "
            "privileged; `(sampled)` ones act on the agents' observations at the control rate; "
            "`zero` applies no force; a saved model is privileged when its residual base acts "
            "on the true state or its teacher did (its note says so; results.csv: column "
            "`information`). Integrator: the method, substeps per control period and "
            "step h of each row's env (the analytic rows take the task's default for their "
            "reference; a saved model keeps the interface it was trained with, its "
            "`model.json`).",
        ]
        settings = {r.integrator for r in self.runners if r.integrator}
        if len(settings) > 1:
            lines.append(
                f"\nThe rows do not all integrate alike ({'; '.join(sorted(settings))}): a "
                "row's errors include its own setting's integration error "
                "(docs/accuracy.md measures it per task and setting). To evaluate the analytic "
                "rows the way a saved model integrates, pass its setting as options (e.g. "
                "`--set substeps=5`)."
            )
        if self.options.get("obs_noise", 0):
            lines.append(
                "\nSensor noise (`obs_noise`) enters the observations only: the embedded reference "
                "controllers act on the true state, so it affects learned policies (and "
                "`policy:` runs), not `adaptive`/`ida-pbc`/`gradient`."
            )
        notes = [f"- `{r.label}` = `{r.spec}`" + (f" ({r.note})" if r.note else "")
                 for r in self.runners]
        lines += ["", *notes, ""]
        return "\n".join(lines)

    def rows(self) -> list[dict]:
        """One flat dict per policy: its label, spec and integrator, counts,
        ``<metric>_mean/_lo/_hi`` and last its ``information`` (:data:`INFORMATION`:
        ``privileged`` rows use the true state)."""
        out = []
        for r, s in zip(self.runners, self.summaries, strict=True):
            row = {"policy": r.label, "spec": r.spec, "integrator": r.integrator, "n": s["n"],
                   "settled": s["settled"], "collisions": s["collisions"],
                   "diverged": s["diverged"]}
            for n in METRICS:
                row[f"{n}_mean"], row[f"{n}_lo"], row[f"{n}_hi"] = s[n]
            row["information"] = r.information
            out.append(row)
        return out

    def write(self, out_dir: str | Path, plots: bool = True) -> list[Path]:
        """Write ``results.md``, ``results.csv``, ``episodes.csv`` and (optionally) the plots
        (:func:`output_files`)."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        files = [out_dir / name for name in RESULT_FILES]
        files[0].write_text(self.markdown())
        rows = self.rows()
        with open(files[1], "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        with open(files[2], "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["policy", "seed", *METRICS, "reason"])
            for ep in self.episodes:
                for i, s in enumerate(ep.seeds):
                    w.writerow([ep.label, int(s), *(repr(float(ep.metrics[n][i])) for n in METRICS),
                                ep.reason[i]])
        if plots:
            files += plot(self, out_dir)
        self.files = files
        return files


MAX_EVAL_SAMPLES = 10**8
"""Bound on (control steps + 1) x seeds of one policy's rollout (its recorded errors)."""


class EvalInputError(ValueError):
    """A bad argument of :func:`evaluate`; ``argument`` is the name of the parameter."""

    def __init__(self, argument: str, message: str):
        super().__init__(message)
        self.argument = argument


@dataclass
class EvalPlan:
    """A checked evaluation: scenario, options, seeds, horizon and loaded runners."""

    scenario: str
    env_scenario: str
    options: dict
    seeds: list
    tol: float
    t_final: float
    runners: list


def unique_labels(labels: list[str]) -> list[str]:
    """``labels`` with each repeat of a label suffixed ``#2``, ``#3``, ... so that no two are
    equal, also when a given label already looks like a suffixed one (``["a#2", "a", "a"]`` ->
    ``["a#2", "a", "a#3"]``)."""
    taken, out = set(labels), []
    count: dict[str, int] = {}
    for label in labels:
        if label not in out:
            out.append(label)
            continue
        k = count.get(label, 1)
        while f"{label}#{k}" in taken or k == 1:
            k += 1
        count[label] = k
        taken.add(f"{label}#{k}")
        out.append(f"{label}#{k}")
    return out


def check_options(options) -> dict:
    """``options`` (env options given on top of a task's) as a dict; :class:`EvalInputError`
    (argument ``options``) for a key that is not an env option of its own (``scenario``: the
    task is an argument of its own) or a value nested deeper than :data:`MAX_OPTION_DEPTH`."""
    options = dict(options or {})
    if "scenario" in options:
        raise EvalInputError("options", "scenario is not an env option: the task is chosen by "
                                        f"the scenario argument (got scenario="
                                        f"{short_repr(options['scenario'])})")
    for key, value in options.items():
        if nesting_depth(value) > MAX_OPTION_DEPTH:
            raise EvalInputError("options", f"env option {key}: nested more than "
                                            f"{MAX_OPTION_DEPTH} levels deep")
    return options


def check_sampling(task, seed: int) -> None:
    """ValueError unless ``task`` (a FormationTask) can sample an initial condition: one is
    drawn from ``np_random(seed)`` (e.g. a ``collision_dist`` that no random placement keeps
    apart fails here, before any rollout, not during one)."""
    from gymnasium.utils import seeding

    try:
        task.sample(seeding.np_random(int(seed))[0], 1)
    except RuntimeError as exc:
        raise ValueError(str(exc)) from None


def _is_int(x) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def plan_evaluation(policies, scenario: str = "paper_tetrahedron", n_seeds: int = 100,
                    seed_start: int = EVAL_SEED_START, tol: float = 0.05,
                    options: dict | None = None, t_final: float | None = None,
                    labels: list[str] | None = None, trust: bool = False) -> EvalPlan:
    """Check the arguments of :func:`evaluate` and load its policies, before any rollout.

    Raises :class:`EvalInputError` (a ValueError) naming the bad argument in ``argument``:
    every env option is validated on its own (so the message names it) and together, every
    policy's env is built once, saved models are loaded and must fit the scenario's spaces.
    """
    from .envs.task import EnvConfig, FormationTask

    if isinstance(policies, str) or not policies:
        raise EvalInputError("policies", f"expected a non-empty list of policy specs, got "
                                         f"{policies!r}")
    for spec in policies:
        if not isinstance(spec, str) or not spec:
            raise EvalInputError("policies", f"policy specs must be non-empty strings, got "
                                             f"{spec!r}")
    if not _is_int(n_seeds) or n_seeds < 1:
        raise EvalInputError("n_seeds", f"the number of seeds must be an integer >= 1, got "
                                        f"{n_seeds!r}")
    if not _is_int(seed_start) or seed_start < 0:
        raise EvalInputError("seed_start", f"seeds must be integers >= 0, got a first seed of "
                                           f"{seed_start!r}")
    n_seeds, seed_start = int(n_seeds), int(seed_start)
    from .envs.batched import MAX_NUM_ENVS

    if n_seeds > MAX_NUM_ENVS:  # a policy's seeds are rolled out as one batch
        raise EvalInputError("n_seeds", f"at most {MAX_NUM_ENVS} seeds (one batch of episodes), "
                                        f"got {n_seeds}")
    if seed_start + n_seeds - 1 > MAX_EVAL_SEED:
        raise EvalInputError("seed_start", f"seeds must be <= 2**63 - 1: {n_seeds} seeds from "
                                           f"{seed_start} end at {seed_start + n_seeds - 1}")
    if not (isinstance(tol, int | float) and math.isfinite(tol) and tol > 0):
        raise EvalInputError("tol", f"tol must be a finite number > 0, got {tol!r}")
    if t_final is not None and not (isinstance(t_final, int | float) and math.isfinite(t_final)
                                    and t_final > 0):
        raise EvalInputError("t_final", f"t_final must be a finite number > 0 (s), got "
                                        f"{t_final!r}")
    labels = list(labels or [])
    if len(labels) > len(policies) or not all(isinstance(x, str) and x for x in labels):
        raise EvalInputError("labels", f"expected at most one non-empty name per policy "
                                       f"({len(policies)}), got {labels!r}")
    if not isinstance(scenario, str):
        raise EvalInputError("scenario", f"scenario must be a name, got {scenario!r}")
    env_scenario, opts = scenario_options(scenario)
    try:
        FormationTask(EnvConfig.make(env_scenario, **opts))
    except (ValueError, TypeError) as exc:
        raise EvalInputError("scenario", f"scenario {scenario!r}: {exc}") from None
    options = check_options(options)
    for key, value in options.items():
        try:
            check_option(env_scenario, opts, key, value)
        except (ValueError, TypeError) as exc:
            raise EvalInputError("options", f"env option {key}={short_repr(value)}: {exc}") from None
    opts.update(options)
    try:
        cfg = EnvConfig.make(env_scenario, **opts)
        check_sampling(FormationTask(cfg), seed_start)
    except (ValueError, TypeError) as exc:
        raise EvalInputError("options", f"env options {short_repr(options)} on {scenario!r}: "
                                        f"{exc}") from None
    t_final = float(cfg.max_steps * cfg.dt) if t_final is None else float(t_final)

    runners = []
    for i, spec in enumerate(policies):
        try:
            r = make_runner(spec, opts, labels[i] if i < len(labels) else None, env_scenario,
                            trust=trust)
        except (ValueError, TypeError) as exc:
            raise EvalInputError("policies", str(exc)) from None
        ropts = dict(r.options)
        try:
            dt = float(EnvConfig.make(env_scenario, **ropts).dt)
        except (ValueError, TypeError) as exc:
            raise EvalInputError("policies", f"policy {spec!r} on {scenario!r}: {exc}") from None
        periods = t_final / dt
        if not periods <= MAX_EVAL_SAMPLES:  # also inf: t_final = 1e308 at a small dt
            raise EvalInputError("t_final", f"t_final = {t_final:g} s at dt = {dt:g} s (policy "
                                            f"{spec!r}) is more than {MAX_EVAL_SAMPLES:.0e} "
                                            "control periods")
        n_steps = int(round(periods))
        if n_steps < 1:
            raise EvalInputError("t_final", f"t_final = {t_final:g} s is less than half the "
                                            f"control period dt = {dt:g} s of policy {spec!r}")
        if (n_steps + 1) * n_seeds > MAX_EVAL_SAMPLES:
            raise EvalInputError(
                "t_final", f"t_final = {t_final:g} s at dt = {dt:g} s (policy {spec!r}) is "
                           f"{n_steps} steps x {n_seeds} seeds; at most {MAX_EVAL_SAMPLES:.0e} "
                           "recorded samples: shorten the horizon or use fewer seeds")
        ropts["max_steps"] = n_steps
        try:
            task = FormationTask(EnvConfig.make(env_scenario, **ropts))
        except (ValueError, TypeError) as exc:
            raise EvalInputError("policies", f"policy {spec!r} on {scenario!r}: {exc}") from None
        try:
            r.check(task)
        except ValueError as exc:
            raise EvalInputError("policies", str(exc)) from None
        r.integrator = integrator_label(task.config)
        # what the env it runs in resolves (a task's own reference_input included) decides
        cfg = task.config
        base_true = cfg.action_mode == "residual" and cfg.reference_input == "true"
        if base_true:
            r.mark_privileged(PRIVILEGED)
        elif r.note.startswith(PRIVILEGED) and r.information == "privileged":
            # options that left reference_input to a task whose default is "measured"
            r.information = "agents"
            r.note = r.note[len(PRIVILEGED):].removeprefix("; ")
        runners.append(r)
    for r, label in zip(runners, unique_labels([r.label for r in runners]), strict=True):
        r.label = label
    seeds = eval_seeds(n_seeds, seed_start)  # after every bound on their number
    return EvalPlan(scenario, env_scenario, opts, seeds, float(tol), t_final, runners)


def run_plan(plan: EvalPlan, progress: bool = False) -> EvalResult:
    """Roll out every runner of a checked :class:`EvalPlan` and summarize."""
    runners = plan.runners
    if progress and len(runners) > 1:  # the per-step bar of each rollout sits below this one
        from tqdm.auto import tqdm

        runners = tqdm(runners, desc="policies", unit="policy", leave=False)
    episodes = [rollout(r, plan.env_scenario, plan.seeds, plan.t_final, plan.tol, progress)
                for r in runners]
    res = EvalResult(plan.scenario, plan.env_scenario, plan.options, plan.seeds, plan.tol,
                     plan.t_final, episodes, plan.runners)
    res.summaries = [summarize(ep) for ep in episodes]
    return res


def evaluate(policies, scenario: str = "paper_tetrahedron", n_seeds: int = 100,
             seed_start: int = EVAL_SEED_START, tol: float = 0.05, options: dict | None = None,
             t_final: float | None = None, progress: bool = False,
             labels: list[str] | None = None, trust: bool = False) -> EvalResult:
    """Evaluate policy specs on ``n_seeds`` held-out seeds of a named scenario.

    ``options`` override the scenario's env options; ``t_final`` (s) defaults to the scenario's
    ``max_steps * dt`` (30 s). See the module docstring for the specs and metrics. Every argument
    is checked (:func:`plan_evaluation`) before the first rollout. ``trust``: saved SB3 models
    (which unpickle) may be loaded; without it they are refused
    (:class:`~formation_env.saved.UntrustedPickleError`).
    """
    plan = plan_evaluation(policies, scenario, n_seeds, seed_start, tol, options, t_final, labels,
                           trust)
    return run_plan(plan, progress)


# --- plots -------------------------------------------------------------------------------------


def plot(res: EvalResult, out_dir: Path) -> list[Path]:
    """``error_vs_time.png`` (mean and 10-90% band of max_k ``|e_k|`` per policy) and
    ``trajectories.png`` (the first seed's paths, one panel per policy)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - optional extra
        raise ImportError("plots need matplotlib: pip install 'formation-env[plot]'") from exc

    files = []
    fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
    for ep in res.episodes:
        x = np.maximum(ep.max_err, 1e-6)
        mean = x.mean(axis=1)
        lo, hi = np.quantile(x, [0.1, 0.9], axis=1)
        (line,) = ax.plot(ep.t, mean, label=ep.label, lw=1.5)
        ax.fill_between(ep.t, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    ax.axhline(res.tol, color="k", ls=":", lw=1, label=f"tol {res.tol:g} m")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"max$_k$ |$\|z_k\| - d_k$| (m)")
    ax.set_title(f"{res.scenario}: mean and 10-90% band over {len(res.seeds)} seeds")
    ax.legend(fontsize=8)
    files.append(out_dir / PLOT_FILES[0])
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    n = len(res.episodes)
    fig = plt.figure(figsize=(3.6 * n, 3.6), constrained_layout=True)
    for k, ep in enumerate(res.episodes):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        q = ep.q_first
        for i in range(q.shape[1]):
            (line,) = ax.plot(q[:, i, 0], q[:, i, 1], q[:, i, 2], lw=1)
            ax.scatter(*q[0, i], color=line.get_color(), marker="o", s=12)
            ax.scatter(*q[-1, i], color=line.get_color(), marker="*", s=40)
        ax.set_title(f"{ep.label} (seed {int(ep.seeds[0])})", fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
    files.append(out_dir / PLOT_FILES[1])
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files
