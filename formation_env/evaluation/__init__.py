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

The package's modules, each importing only those before it: :mod:`~formation_env.evaluation.specs`
(the spec language, information labels, seeds, option checks),
:mod:`~formation_env.evaluation.statistics` (metrics, intervals, summaries),
:mod:`~formation_env.evaluation.rollouts` (runners, the batched rollout and its compiled fast
path), :mod:`~formation_env.evaluation.report` (tables, csv, plots) and
:mod:`~formation_env.evaluation.plan` (checked arguments to results); every public name is
re-exported here.
"""

from ..saved import INTERFACE_OPTIONS
from .plan import MAX_EVAL_SAMPLES, EvalPlan, check_sampling, evaluate, plan_evaluation, run_plan
from .report import PLOT_FILES, RESULT_FILES, EvalResult, output_files, plot
from .rollouts import (
    CallableRunner,
    DistributedRunner,
    PolicyError,
    Runner,
    SavedRunner,
    compiled_rollout_ok,
    finite_actions,
    make_runner,
    rollout,
    split_observations,
    start_episodes,
)
from .rollouts import _task as _task
from .specs import (
    ANALYTIC,
    CALLABLE_SPEC,
    DEFAULT_TASK,
    DISTRIBUTED_U_MAX,
    EVAL_SEED_START,
    INFORMATION,
    INTEGRATOR_OPTIONS,
    MAX_EVAL_SEED,
    PRIVILEGED,
    PRIVILEGED_TEACHER,
    SAMPLED_DATA,
    EvalInputError,
    check_option,
    check_options,
    eval_seeds,
    integrator_label,
    is_builtin_spec,
    is_saved_model_spec,
    read_model_meta,
    saved_model_task,
    saved_model_tasks,
    scenario_options,
    task_horizon,
    trained_integrator,
    unique_labels,
)
from .statistics import METRIC_LABELS, METRICS, Episodes, mean_ci, settling_times, summarize, wilson

__all__ = [
    "ANALYTIC",
    "CALLABLE_SPEC",
    "CallableRunner",
    "DEFAULT_TASK",
    "DISTRIBUTED_U_MAX",
    "DistributedRunner",
    "EVAL_SEED_START",
    "Episodes",
    "EvalInputError",
    "EvalPlan",
    "EvalResult",
    "INFORMATION",
    "INTEGRATOR_OPTIONS",
    "INTERFACE_OPTIONS",
    "MAX_EVAL_SAMPLES",
    "MAX_EVAL_SEED",
    "METRICS",
    "METRIC_LABELS",
    "PLOT_FILES",
    "PRIVILEGED",
    "PRIVILEGED_TEACHER",
    "PolicyError",
    "RESULT_FILES",
    "Runner",
    "SAMPLED_DATA",
    "SavedRunner",
    "check_option",
    "check_options",
    "check_sampling",
    "compiled_rollout_ok",
    "eval_seeds",
    "evaluate",
    "finite_actions",
    "integrator_label",
    "is_builtin_spec",
    "is_saved_model_spec",
    "make_runner",
    "mean_ci",
    "output_files",
    "plan_evaluation",
    "plot",
    "read_model_meta",
    "rollout",
    "run_plan",
    "saved_model_task",
    "saved_model_tasks",
    "scenario_options",
    "settling_times",
    "split_observations",
    "start_episodes",
    "summarize",
    "task_horizon",
    "trained_integrator",
    "unique_labels",
    "wilson",
]
