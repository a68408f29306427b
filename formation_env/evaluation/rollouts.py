"""What drives an evaluation and how its episodes are run.

The runners (:class:`Runner` and its kinds, built from a policy spec by :func:`make_runner`), the
batched rollout of one runner on a set of seeds (:func:`rollout`, :func:`start_episodes`) and its
compiled fast path (:func:`compiled_rollout_ok`: the whole episode in one compiled call).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..saved import INTERFACE_OPTIONS, privileged_base  # how a learned policy acts, observes
from .specs import (
    ANALYTIC,
    CALLABLE_SPEC,
    DISTRIBUTED_U_MAX,
    EVAL_SEED_START,
    PRIVILEGED,
    PRIVILEGED_TEACHER,
    _looks_saved,
    _norm,
)
from .statistics import Episodes, settling_times

if TYPE_CHECKING:
    from ..envs.batched import BatchedEpisodes
    from ..envs.parallel import FormationParallelEnv
    from ..envs.task import EnvConfig, FormationTask
    from ..saved import SavedPolicy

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

    def __init__(self, label: str, spec: str, options: dict[str, Any], note: str = "") -> None:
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

    def reset(self, task: FormationTask, n: int) -> None:
        """Start n episodes."""

    def check(self, task: FormationTask) -> None:
        """Raise ValueError if this runner cannot drive ``task`` (checked before any rollout)."""

    def act(self, task: FormationTask, observations: list[np.ndarray]) -> np.ndarray:
        n = observations[0].shape[0]
        return np.zeros((n, task.n_agents, 3))


class DistributedRunner(Runner):
    """One :mod:`formation_env.policies` instance per episode (each agent acts on its own obs)."""

    kind = "distributed"

    def __init__(self, label: str, spec: str, options: dict[str, Any], name: str) -> None:
        super().__init__(label, spec, options)
        self.name = name

    def reset(self, task: FormationTask, n: int) -> None:
        from ..policies import make_policy

        self.policies = [make_policy(self.name, task) for _ in range(n)]

    def act(self, task: FormationTask, observations: list[np.ndarray]) -> np.ndarray:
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

    def __init__(self, label: str, spec: str, options: dict[str, Any], policy: SavedPolicy,
                 note: str = "") -> None:
        super().__init__(label, spec, options, note)
        self.policy = policy
        self.path = policy.path
        if policy.privileged == "privileged teacher":
            self.mark_privileged(PRIVILEGED_TEACHER)

    @property
    def meta(self) -> dict[str, Any]:
        """The model's ``model.json`` as JSON (:attr:`formation_env.saved.SavedPolicy.meta`)."""
        return self.policy.meta

    def _load(self) -> None:
        """Load the model (and its observation statistics); ValueError names a bad file."""
        self.policy.load()

    def check(self, task: FormationTask) -> None:
        """The policy fits ``task`` and acts finitely on a sampled episode's observations."""
        self.policy.check_task(task)
        self.act(task, task.observe(task.sample(_check_rng(), 1), None))

    def act(self, task: FormationTask, observations: list[np.ndarray]) -> np.ndarray:
        return finite_actions(self.spec, task, self.policy.act_batch(task, observations))


class PolicyError(ValueError):
    """A policy of the user's (``module:function`` or a saved one) failed while it was being
    evaluated: its factory or ``act`` raised, or it returned a bad (e.g. non-finite) action. The
    message names the policy spec."""


def finite_actions(spec: str, task: FormationTask, out: np.ndarray) -> np.ndarray:
    """``out`` (actions (B, N, 3) of policy ``spec`` on ``task``); :class:`PolicyError` naming the
    policy and the agent if one is not finite (a NaN action would end every episode as a
    collision, silently)."""
    if not np.isfinite(out).all():
        b, i = (int(x) for x in np.argwhere(~np.isfinite(out))[0][:2])
        raise PolicyError(f"policy {spec!r}: agent {task.names[i]!r} got a non-finite "
                          f"action {out[b, i, :int(task.n_free[i])].tolist()}")
    return out


def _check_rng() -> np.random.Generator:
    """The generator of the observations a policy is checked on: the first held-out seed's."""
    from gymnasium.utils import seeding

    return seeding.np_random(EVAL_SEED_START)[0]



class CallableRunner(DistributedRunner):
    """A policy made by an importable factory ``module:function`` (see
    :mod:`formation_env.evaluation`).

    Driven like :class:`DistributedRunner`: one policy per episode, each agent's observation
    in, each agent's action out; the actions are checked (one per agent, of its own size,
    finite) and clipped to [-1, 1] as the envs clip them.
    """

    kind = "callable"

    def __init__(self, label: str, spec: str, options: dict[str, Any],
                 factory: Callable[..., Any]) -> None:
        Runner.__init__(self, label, spec, options)
        self.factory = factory

    def _env(self, task: FormationTask) -> FormationParallelEnv:
        """The ParallelEnv handed to the factory: the evaluated task with this runner's options."""
        from dataclasses import fields

        from ..envs import FormationParallelEnv

        cfg = task.config
        return FormationParallelEnv(cfg.scenario, **{f.name: getattr(cfg, f.name)
                                                     for f in fields(cfg) if f.name != "scenario"})

    def _make(self, env: FormationParallelEnv) -> Any:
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

    def reset(self, task: FormationTask, n: int) -> None:
        env = self._env(task)
        self.policies = [self._make(env) for _ in range(n)]

    def check(self, task: FormationTask) -> None:
        """Make one policy and act once on a sampled episode's observations."""
        obs = task.observe(task.sample(_check_rng(), 1), None)
        self.policies = [self._make(self._env(task))]
        self.act(task, obs)

    def act(self, task: FormationTask, observations: list[np.ndarray]) -> np.ndarray:
        from ..envs.parallel import pack_actions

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


def _takes_argument(fn: Callable[..., Any]) -> bool:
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


def _import_factory(spec: str) -> Callable[..., Any]:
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


def _callable_runner(spec: str, base: dict[str, Any], label: str | None) -> CallableRunner:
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


def _differs(policy: SavedPolicy, eval_scenario: str | None, base: dict[str, Any]) -> list[str]:
    """Env options (physics, not interface) in which the evaluation differs from training."""
    from ..envs.task import EnvConfig

    skip = {*INTERFACE_OPTIONS, *policy.interface, "max_steps", "backend", "render_mode",
            "scenario", "on_invalid_action"}
    try:
        trained = EnvConfig.make(policy.task, **policy.env_options)
        evaluated = EnvConfig.make(eval_scenario or policy.task, **base)
    except (ValueError, TypeError):  # reported by plan_evaluation, with the argument
        return []
    return sorted(k for k in EnvConfig.__dataclass_fields__
                  if k not in skip and _norm(getattr(trained, k)) != _norm(getattr(evaluated, k)))


def make_runner(spec: str, scenario_opts: Mapping[str, Any], label: str | None = None,
                scenario: str | None = None, trust: bool = False) -> Runner:
    """The :class:`Runner` of a policy spec (see :mod:`formation_env.evaluation`) on a scenario's
    options.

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
        from ..policies import POLICIES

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
        from ..saved import load_policy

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



_TASKS: dict = {}
_TASKS_MAX = 32


def _task(cfg: EnvConfig) -> FormationTask:
    """The FormationTask of an EnvConfig, built once per config (building one validates the
    scenario and sets up its sparse structure: milliseconds, the cost of a whole compiled
    rollout of one episode). A task holds no episode state (that is in its batches)."""
    from ..envs.task import FormationTask

    try:
        task = _TASKS.get(cfg)
    except TypeError:  # an unhashable option value
        return FormationTask(cfg)
    if task is None:
        if len(_TASKS) >= _TASKS_MAX:
            _TASKS.clear()
        task = _TASKS[cfg] = FormationTask(cfg)
    return task


def start_episodes(runner: Runner, scenario: str, seeds: Sequence[int] | np.ndarray, t_final: float
                   ) -> tuple[FormationTask, BatchedEpisodes, Any, float, int]:
    """``(task, episodes, summary, dt, n_steps)``: the episodes of ``runner`` on ``scenario``
    from ``reset(seed=s)`` for every seed (the stepper of the vector envs, one batch), reset, with
    ``max_steps`` the control periods of ``t_final`` s, and ``runner`` reset for them."""
    from ..envs.batched import BatchedEpisodes
    from ..envs.task import EnvConfig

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


def split_observations(task: FormationTask, obs: np.ndarray) -> list[np.ndarray]:
    """The batch's flat observations (B, total) as the per-agent list runners act on."""
    return [obs[:, o:o + d] for o, d in zip(task.obs_off, task.obs_dims, strict=True)]


def rollout(runner: Runner, scenario: str, seeds: Iterable[int], t_final: float, tol: float = 0.05,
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
    assert episodes.batch is not None  # reset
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
    steps: Iterable[int] = range(n_steps)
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
        assert b is not None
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
    from ..envs.task import REASONS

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


def compiled_rollout_ok(task: FormationTask, runner: Runner) -> bool:
    """Whether :func:`rollout` can run ``runner`` on ``task`` as one compiled call: the task's
    fused compiled period can run a whole rollout under a constant zero action
    (:meth:`FormationTask.compiled_rollout_applies
    <formation_env.envs.task.FormationTask.compiled_rollout_applies>`), and ``runner`` gives one
    (the plain :class:`Runner`: ``zero`` and the privileged analytic controllers)."""
    return bool(task.compiled_rollout_applies() and type(runner).act is Runner.act
                and runner.kind == "constant")


def _compiled_periods(task: FormationTask, episodes: BatchedEpisodes, max_err0: np.ndarray,
                      rms_err0: np.ndarray, q_first0: np.ndarray, n_steps: int) -> tuple[Any, ...]:
    """The loop of :func:`rollout` as one compiled call (threads claiming chunks of episodes for
    large batches): ``(max_err, rms_err, q_first, reason, peak_lambda, effort, return)`` with the
    Python loop's bits (see :func:`~formation_env.compiled.period.rollout_periods`)."""
    from ..compiled.dispatch import CLAIM_CHUNK
    from ..compiled.threads import PARALLEL_MIN_BATCH, n_threads, run_claimed
    from ..envs.rewards import R_MIN

    b = episodes.batch
    assert b is not None  # reset
    m, n = b.q.shape[:2]
    # the action is zero at every period: its force (frames turned) is that of every period
    u_ext = np.ascontiguousarray(task.action_to_force(np.zeros((m, n, 3)), b))
    from ..envs.period import FusedPeriod

    period = task.period
    assert isinstance(period, FusedPeriod)  # compiled_rollout_ok said so
    nv, nr, cy, sy = task.kernel_inputs(b)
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
    call = period.kernel
    if m < PARALLEL_MIN_BATCH or n_threads() <= 1:
        call.kernels_for(m)[1](*per_episode, q_first, True, n_steps, task.obs_total, R_MIN,
                               *call.plan)
    else:  # the threads claim chunks of episodes until none is left
        run_claimed(call.claimed_for(m)[1], CLAIM_CHUNK,
                    (*per_episode, q_first, n_steps, task.obs_total, R_MIN, *call.plan))
    return (np.ascontiguousarray(max_err.T), np.ascontiguousarray(rms_err.T), q_first, reason,
            peak_lam, effort, ep_return)




