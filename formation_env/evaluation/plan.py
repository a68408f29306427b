"""An evaluation from its arguments to its results: :func:`plan_evaluation` checks every
argument and loads the policies (an :class:`EvalPlan`) before any rollout, :func:`run_plan`
rolls them out and summarizes, :func:`evaluate` does both."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..core.checks import short_repr
from .report import EvalResult
from .rollouts import make_runner, rollout
from .specs import (
    EVAL_SEED_START,
    MAX_EVAL_SEED,
    PRIVILEGED,
    EvalInputError,
    _is_int,
    check_option,
    check_options,
    eval_seeds,
    integrator_label,
    scenario_options,
    unique_labels,
)
from .statistics import summarize

if TYPE_CHECKING:
    from ..envs.task import FormationTask

MAX_EVAL_SAMPLES = 10**8
"""Bound on (control steps + 1) x seeds of one policy's rollout (its recorded errors)."""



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



def check_sampling(task: FormationTask, seed: int) -> None:
    """ValueError unless ``task`` (a FormationTask) can sample an initial condition: one is
    drawn from ``np_random(seed)`` (e.g. a ``collision_dist`` that no random placement keeps
    apart fails here, before any rollout, not during one)."""
    from gymnasium.utils import seeding

    try:
        task.sample(seeding.np_random(int(seed))[0], 1)
    except RuntimeError as exc:
        raise ValueError(str(exc)) from None



def plan_evaluation(policies: Sequence[str], scenario: str = "paper_tetrahedron", n_seeds: int = 100,
                    seed_start: int = EVAL_SEED_START, tol: float = 0.05,
                    options: dict | None = None, t_final: float | None = None,
                    labels: list[str] | None = None, trust: bool = False) -> EvalPlan:
    """Check the arguments of :func:`evaluate` and load its policies, before any rollout.

    Raises :class:`EvalInputError` (a ValueError) naming the bad argument in ``argument``:
    every env option is validated on its own (so the message names it) and together, every
    policy's env is built once, saved models are loaded and must fit the scenario's spaces.
    """
    from ..envs.task import EnvConfig, FormationTask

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
    from ..envs.batched import MAX_NUM_ENVS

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


def evaluate(policies: Sequence[str], scenario: str = "paper_tetrahedron", n_seeds: int = 100,
             seed_start: int = EVAL_SEED_START, tol: float = 0.05, options: dict | None = None,
             t_final: float | None = None, progress: bool = False,
             labels: list[str] | None = None, trust: bool = False) -> EvalResult:
    """Evaluate policy specs on ``n_seeds`` held-out seeds of a named scenario.

    ``options`` override the scenario's env options; ``t_final`` (s) defaults to the scenario's
    ``max_steps * dt`` (30 s). See :mod:`formation_env.evaluation` for the specs and metrics.
    Every argument is checked (:func:`plan_evaluation`) before the first rollout. ``trust``: saved
    SB3 models (which unpickle) may be loaded; without it they are refused
    (:class:`~formation_env.saved.UntrustedPickleError`).
    """
    plan = plan_evaluation(policies, scenario, n_seeds, seed_start, tol, options, t_final, labels,
                           trust)
    return run_plan(plan, progress)




