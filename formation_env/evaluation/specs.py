"""The policy-spec language of the evaluation and the labels of its policies.

What a spec names (``zero``, :data:`ANALYTIC`, ``sampled:<name>``, ``policy:<name>[@<dt>]``, a
saved model, ``module:function``) is described in :mod:`formation_env.evaluation`; this module
reads specs (which are built in, which name a saved model and its training task), holds the
information labels of the results (:data:`INFORMATION`, :data:`PRIVILEGED`), the held-out seeds
and the checks of the env options an evaluation is given. It builds no env and runs nothing.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.checks import MAX_OPTION_DEPTH, nesting_depth, short_repr
from ..task_registry import get_task

if TYPE_CHECKING:
    from ..envs.task import EnvConfig

EVAL_SEED_START = 10_000
"""First held-out evaluation seed; training uses seeds below it."""



ANALYTIC = ("adaptive", "ida-pbc", "gradient", "pid", "adaptive-zoh")
"""The analytic controllers of the evaluation specs (each as ``<name>``, privileged, and as
``sampled:<name>``): the paper's laws and the two sampled-data designs for the control period
(:data:`SAMPLED_DATA`)."""
SAMPLED_DATA = ("pid", "adaptive-zoh")
"""The controllers designed for the zero-order hold at the env's ``dt``
(:class:`~formation_env.core.controllers.Pid`,
:class:`~formation_env.core.controllers.AdaptiveZoh`); their plain names run their
continuous-time form on the true state (privileged), like the paper's laws."""


def scenario_options(name: str) -> tuple[str, dict[str, Any]]:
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


def saved_model_tasks(policies: Iterable[object]) -> dict[str, str]:
    """The training tasks of the saved models among the policy specs (read from their
    ``model.json``), each with the first spec trained on it: ``{task: spec}``, in the order of
    ``policies`` (empty if there is no saved model).

    Raises
    ------
    EvalInputError
        ``argument="policies"``: a model's ``model.json`` is bad (names the file).
    """
    from ..saved import load_policy

    tasks: dict[str, str] = {}
    for spec in policies:
        if isinstance(spec, str) and spec and is_saved_model_spec(spec):
            try:
                tasks.setdefault(load_policy(spec).task, spec)
            except ValueError as exc:
                raise EvalInputError("policies", str(exc)) from None
    return tasks


def saved_model_task(policies: Iterable[object]) -> str | None:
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



CALLABLE_SPEC = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
"""``module:function`` (dotted names on both sides): a policy factory to import."""



def _norm(x: object) -> object:
    return list(x) if isinstance(x, tuple) else x



INTEGRATOR_OPTIONS = ("method", "substeps", "dt")
"""The env options that decide how a control period is integrated (and how long it is)."""


def trained_integrator(paths: Iterable[str | Path]) -> dict[str, Any]:
    """The integrator options (:data:`INTEGRATOR_OPTIONS`) that the saved models at ``paths``
    (run directories or model files) all recorded in their ``model.json``, when they agree:
    pass them as ``options`` to evaluate analytic controllers the way those models were
    trained and are evaluated (with ``t_final=task_horizon(task)``: a ``dt`` of their own would
    otherwise change the default horizon, ``max_steps * dt``). ``{}`` when there are no paths,
    or they differ, or one does not record them all."""
    from ..saved import load_policy

    settings = {tuple(load_policy(p).interface.get(k) for k in INTEGRATOR_OPTIONS)
                for p in paths}
    if len(settings) != 1:
        return {}
    setting = settings.pop()
    return {} if None in setting else dict(zip(INTEGRATOR_OPTIONS, setting, strict=True))


def task_horizon(scenario: str) -> float:
    """The default evaluation horizon of a named scenario, s: its ``max_steps * dt`` (what
    :func:`plan_evaluation` takes without ``t_final`` and without options)."""
    from ..envs.task import EnvConfig

    env_scenario, opts = scenario_options(scenario)
    cfg = EnvConfig.make(env_scenario, **opts)
    return float(cfg.max_steps * cfg.dt)


def integrator_label(cfg: EnvConfig) -> str:
    """How an env of config ``cfg`` integrates a control period: the method, the substeps and
    the step h, e.g. ``"rk4 x3, h 16.7 ms"``."""
    return f"{cfg.method} x{cfg.substeps}, h {1e3 * cfg.dt / cfg.substeps:.3g} ms"


def read_model_meta(meta_path: Path) -> dict[str, Any]:
    """Read and check a saved model's ``model.json`` (:func:`formation_env.saved.read_meta`)."""
    from ..saved import read_meta

    return read_meta(meta_path)


def _finite(v: object) -> bool:
    if isinstance(v, float | np.floating):
        return math.isfinite(v)
    if isinstance(v, list | tuple):
        return all(_finite(x) for x in v)
    return True


def check_option(env_scenario: str, base: Mapping[str, Any], key: str, value: object) -> None:
    """Raise ValueError/TypeError unless env option ``key=value`` is valid on top of ``base``."""
    from ..envs.task import EnvConfig

    if not _finite(value):
        raise ValueError(f"{key} must be finite, got {value!r}")
    EnvConfig.make(env_scenario, **{**base, key: value})


# --- rollouts ----------------------------------------------------------------------------------



class EvalInputError(ValueError):
    """A bad argument of :func:`evaluate`; ``argument`` is the name of the parameter."""

    def __init__(self, argument: str, message: str) -> None:
        super().__init__(message)
        self.argument = argument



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


def check_options(options: Mapping[str, Any] | None) -> dict[str, Any]:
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



def _is_int(x: object) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)



