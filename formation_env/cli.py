"""Command line ``formation-env``: simulate a scenario, reproduce the paper's figures.

Usage::

    formation-env simulate --scenario paper_tetrahedron --controller adaptive --out run.npz
    formation-env reproduce --out-dir figures/
    python -m formation_env --help

Adding a subcommand: write ``_add_<name>(sub)`` (builds its parser with ``sub.add_parser`` and
``set_defaults(func=_cmd_<name>)``) and ``_cmd_<name>(args) -> int`` (the exit code), then list
``_add_<name>`` in :data:`SUBCOMMANDS`. Shared options (integrator, backend, progress) come from
:func:`add_integrator_args` and :func:`add_progress_arg`.

Bad input never gives a traceback: every argument is checked before any work starts, by its
argparse type or by the subcommand's ``_check_<name>(args)`` (``set_defaults(check=...)``), and a
bad one ends the run with exit status 2 and one line on stderr that names the argument, says what
it must be and what was given (``args.parser.error(msg)``; :class:`Parser` prints no usage
block). A ValueError, TypeError or OSError raised while checking is reported the same way. Once
the work has started, errors are not user input: a diverging simulation exits with status 1 and
its message, anything else is a bug and raises.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ._cli_common import BENCH_MAX_REPEATS, bench_repeats, path_arg, unwritable
from .core.controllers import CONTROLLERS
from .core.integrate import METHODS
from .core.params import DAMPING_MODELS
from .core.simulate import BACKENDS, DEFAULT_DT, SimulationDiverged

PROG = "formation-env"

MAX_STEPS = 10**8
"""Most integrator steps (``t_final / dt``) a command accepts."""

MAX_SAMPLES = 10**7
"""Most recorded samples (``t_final / record_dt``) a command accepts."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (no usage block), exit status 2."""

    def error(self, message: str):
        one_line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {one_line} (see {self.prog} --help)\n")


# --- argument types ------------------------------------------------------------------------------


def finite_float(text: str) -> float:
    """argparse type: a finite float."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return x


def _int_at_least(lo: int):
    def conv(text: str) -> int:
        try:
            x = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}") from None
        if x < lo:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text}")
        return x

    conv.__name__ = f"integer >= {lo}"
    return conv


positive_int = _int_at_least(1)
"""argparse type: an integer >= 1."""

nonnegative_int = _int_at_least(0)
"""argparse type: an integer >= 0."""


def seed_arg(text: str) -> int:
    """argparse type: a seed, an integer in [0, 2**64 - 1] (:data:`~formation_env.core.checks.MAX_SEED`)."""
    from .core.checks import MAX_SEED

    try:
        x = int(text)
    except ValueError:  # also an integer of more than 4300 digits
        x = None
    if x is None or not 0 <= x <= MAX_SEED:
        shown = text if len(text) <= 40 else f"{text[:37]}..."
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**64 - 1], got {shown!r}")
    return x


def check_writable(args: argparse.Namespace, flag: str, path: Path | None,
                   directory: bool = False) -> None:
    """``args.parser.error`` naming ``flag`` unless ``path`` (if given) can be written."""
    if path is not None and (why := unwritable(path, directory)):
        args.parser.error(f"argument {flag}: {why}")


def check_steps(args: argparse.Namespace, record_dt: float | None = None) -> None:
    """Bound ``--t-final / --dt`` by :data:`MAX_STEPS` (and the samples by :data:`MAX_SAMPLES`)."""
    steps = args.t_final / args.dt
    if steps > MAX_STEPS:
        args.parser.error(f"argument --dt: --t-final / --dt must be at most {MAX_STEPS:.0e} "
                          f"integrator steps, got {args.t_final:g} / {args.dt:g} = {steps:.3g}")
    if record_dt is not None and args.t_final / max(record_dt, args.dt) > MAX_SAMPLES:
        args.parser.error(f"argument --record-dt: --t-final / --record-dt must be at most "
                          f"{MAX_SAMPLES:.0e} samples, got {args.t_final:g} / {record_dt:g}")


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (np.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return x


def scenario_name(text: str) -> str:
    """argparse type: a task of :mod:`formation_env.task_registry` (or ``random_<N>``)."""
    from .task_registry import get_task

    try:
        return get_task(text).name
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# --- shared option groups --------------------------------------------------------------------------


def add_integrator_args(p: argparse.ArgumentParser, *, t_final: float = 30.0) -> None:
    """``--t-final --dt --method --backend``: the options of :func:`~formation_env.core.simulate`."""
    g = p.add_argument_group("integrator")
    g.add_argument("--t-final", type=positive_float, default=t_final, metavar="S",
                   help="simulated time, s (default: %(default)s)")
    g.add_argument("--dt", type=positive_float, default=DEFAULT_DT, metavar="S",
                   help="integrator step, s (default: %(default)g)")
    g.add_argument("--method", choices=METHODS, default="rk4",
                   help="integrator (default: %(default)s; rk5 is Butcher's fifth-order "
                   "method, euler is semi-implicit)")
    g.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="auto uses the compiled (numba) integrator when available (default: auto)")


def add_progress_arg(p: argparse.ArgumentParser) -> None:
    """``--progress/--no-progress``; default: a bar when stderr is a terminal."""
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="show a progress bar (default: when stderr is a terminal)")


def want_progress(args: argparse.Namespace) -> bool:
    """Resolve ``--progress``: explicit choice, else whether stderr is a tty (and tqdm exists)."""
    try:
        import tqdm  # noqa: F401
    except ImportError:
        if args.progress:
            args.parser.error("--progress needs tqdm: pip install 'formation-env[plot]'")
        return False
    if args.progress is None:
        return sys.stderr.isatty()
    return bool(args.progress)


def check_dt(args: argparse.Namespace) -> None:
    """Reject a ``--dt`` longer than ``--t-final`` (it would integrate zero steps)."""
    if args.dt > args.t_final:
        args.parser.error(f"--dt ({args.dt:g} s) must not exceed --t-final ({args.t_final:g} s)")


# --- simulate --------------------------------------------------------------------------------------


def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="integrate one closed loop and write its trajectory to an .npz file",
        description="Integrate a scenario's closed loop under one controller, write the recorded "
                    "Trajectory (t, q, p, e, dist_err, lam, u, V, H, dissipated, effort and, for "
                    "the adaptive controller, theta) to an .npz file, and print a summary.",
    )
    p.add_argument("--scenario", "--task", type=scenario_name, default="paper_tetrahedron",
                   help="a task (`formation-env tasks` lists them): its geometry, agents and "
                        "initial condition; env options such as randomisation do not apply "
                        "(default: %(default)s)")
    p.add_argument("--seed", type=seed_arg, default=None,
                   help="seed of a random_<N> scenario (default 0); only for random_<N>")
    p.add_argument("--controller", choices=CONTROLLERS, default="ida-pbc",
                   help="default: %(default)s")
    p.add_argument("--damping", choices=DAMPING_MODELS, default=None,
                   help="plant damping model (default: the scenario's own; paper for "
                        "paper_tetrahedron)")
    add_integrator_args(p)
    p.add_argument("--record-dt", type=positive_float, default=0.01, metavar="S",
                   help="sampling period of the record, s, rounded to a multiple of --dt "
                        "(default: %(default)s)")
    p.add_argument("--gamma", type=positive_float, default=1.0,
                   help="adaptation gain Gamma_R = gamma I (adaptive only; default: %(default)s)")
    p.add_argument("--theta0", type=finite_float, default=0.0,
                   help="initial estimate Theta_R(0) = theta0 I (adaptive only; default: "
                        "%(default)s)")
    p.add_argument("--u-sat", type=positive_float, default=None, metavar="N",
                   help="saturate each agent's actuated force to this norm, N (default: none)")
    p.add_argument("--out", type=path_arg, default=Path("run.npz"),
                   help="output .npz file (default: %(default)s)")
    add_progress_arg(p)
    p.set_defaults(func=_cmd_simulate, check=_check_simulate, parser=p)


def _check_simulate(args: argparse.Namespace) -> None:
    from .task_registry import get_task

    check_dt(args)
    check_steps(args, args.record_dt)
    if args.record_dt is not None and args.record_dt > args.t_final:
        args.parser.error(f"argument --record-dt: must be at most --t-final "
                          f"({args.t_final:g} s), got {args.record_dt:g}")
    if args.seed is not None and not args.scenario.startswith("random_"):
        args.parser.error(f"--seed applies to random_<N> scenarios only, got {args.scenario!r}")
    if args.out.is_dir():  # numpy would write DIR.npz beside it
        args.parser.error(f"argument --out: {args.out} is a directory; give a file name, e.g. "
                          f"{args.out / 'run.npz'}")
    out = args.out if args.out.suffix == ".npz" else args.out.with_name(args.out.name + ".npz")
    check_writable(args, "--out", out)
    args.out_file = out
    kwargs = {} if args.seed is None else {"seed": args.seed}
    try:
        args.scenario_obj = get_task(args.scenario).make_scenario(damping=args.damping,
                                                                  **kwargs)
    except ValueError as exc:
        args.parser.error(f"argument --scenario: {exc}")
    args.show_progress = want_progress(args)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .core.simulate import simulate

    scenario = args.scenario_obj
    adaptive = args.controller == "adaptive"
    ctrl_kwargs = {"gamma": args.gamma, "theta0": args.theta0} if adaptive else {}
    t0 = time.perf_counter()
    try:
        # an escaping run is reported once, as SimulationDiverged, not as numpy overflow warnings
        with np.errstate(over="ignore", invalid="ignore"):
            traj = simulate(
                scenario, args.controller, t_final=args.t_final, dt=args.dt, method=args.method,
                record_dt=args.record_dt, u_sat=args.u_sat, progress=args.show_progress,
                backend=args.backend, **ctrl_kwargs,
            )
    except SimulationDiverged as exc:
        print(f"{PROG} simulate: diverged: {exc}", file=sys.stderr)
        return 1
    except (ImportError, ValueError) as exc:  # backend=numba: no numba, or no compiled form
        args.parser.error(f"argument --backend: {exc}")
    wall = time.perf_counter() - t0

    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
              if k not in ("func", "check", "parser", "scenario_obj", "out_file", "show_progress")}
    config["damping"] = scenario.agents.damping
    arrays = {k: v for k, v in vars(traj).items() if v is not None}
    out = args.out_file
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        np.savez(out, config=np.array(json.dumps(config)), **arrays)
    except OSError as exc:
        args.parser.error(f"argument --out: cannot write {out}: {exc.strerror or exc}")

    print(f"{scenario.name} / {args.controller} / damping {scenario.agents.damping}: "
          f"{args.t_final:g} s, dt {args.dt:g} s ({args.method}), {traj.t.size} samples")
    print(f"  final max |distance error| : {np.abs(traj.dist_err[-1]).max():.3e} m")
    print(f"  final ||p||                : {np.linalg.norm(traj.p[-1]):.3e} kg m/s")
    if args.controller in ("ida-pbc", "adaptive"):
        res = energy_residual(traj)
        note = "  (saturation breaks the identity)" if args.u_sat is not None else ""
        print(f"  energy identity residual   : {res:.3e}  max|V(t)-V(0)+dissipated|/V(0){note}")
    if traj.theta is not None:
        print("  final theta (x y z)        : "
              + "; ".join(" ".join(f"{x:.4g}" for x in th) for th in traj.theta[-1]))
    print(f"  wall time                  : {wall:.2f} s")
    print(f"  wrote {out}")
    return 0


def energy_residual(traj) -> float:
    """:math:`\\max_t |V(t) - V(0) + \\int_0^t v^\\top R_d v| / V(0)` (0 for a perfect integrator)."""
    V0 = float(traj.V[0])
    res = np.abs(traj.V - V0 + traj.dissipated).max()
    return float(res / V0) if V0 > 0 else float(res)


# --- reproduce -------------------------------------------------------------------------------------


def _add_reproduce(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's Section V figures (1-7) and a summary table",
        description="Run paper_tetrahedron with IDA-PBC (known damping) and with the adaptive "
                    "controller (Theta(0) = 0, Gamma = I); write fig1..fig7 as PNG and "
                    "summary.md / summary.json to --out-dir. Needs matplotlib "
                    "(pip install 'formation-env[plot]').",
    )
    p.add_argument("--out-dir", type=path_arg, required=True,
                   help="directory for figures and summary")
    p.add_argument("--damping", choices=DAMPING_MODELS, default="paper",
                   help="plant damping model (default: %(default)s, Table I read literally)")
    add_integrator_args(p)
    add_progress_arg(p)
    p.set_defaults(func=_cmd_reproduce, check=_check_reproduce, parser=p)


def _check_reproduce(args: argparse.Namespace) -> None:
    check_dt(args)
    check_steps(args, 0.01)  # reproduce records every 0.01 s
    if args.t_final < 0.01:
        args.parser.error(f"argument --t-final: must be at least 0.01 s (the figures' sampling "
                          f"period), got {args.t_final:g}")
    check_writable(args, "--out-dir", args.out_dir, directory=True)
    args.show_progress = want_progress(args)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    try:
        result = reproduce(args.out_dir, damping=args.damping, t_final=args.t_final, dt=args.dt,
                           method=args.method, backend=args.backend,
                           progress=args.show_progress)
    except SimulationDiverged as exc:
        print(f"{PROG} reproduce: diverged: {exc}", file=sys.stderr)
        return 1
    except ImportError as exc:
        print(f"{PROG} reproduce: {exc}", file=sys.stderr)
        return 1
    print(result.markdown)
    print(f"wrote {len(result.files)} files to {args.out_dir} in {result.wall_time:.1f} s")
    return 0


# --- evaluate --------------------------------------------------------------------------------------


def add_rollout_args(p: argparse.ArgumentParser, *, seeds: int) -> None:
    """``--labels --seeds --seed-start --tol --t-final --set``: how policies are rolled out
    (evaluate, sweep)."""
    from .evaluation import EVAL_SEED_START

    p.add_argument("--labels", nargs="+", default=None, metavar="NAME",
                   help="table labels of the policies, in order (default: derived from the spec)")
    p.add_argument("--seeds", type=positive_int, default=seeds, metavar="M",
                   help="number of held-out seeds (default: %(default)s)")
    p.add_argument("--seed-start", type=nonnegative_int, default=EVAL_SEED_START, metavar="S",
                   help="first seed (default: %(default)s; training uses seeds below it)")
    p.add_argument("--tol", type=positive_float, default=0.05, metavar="M",
                   help="success tolerance on the final max distance error, m "
                        "(default: %(default)s)")
    p.add_argument("--t-final", type=positive_float, default=None, metavar="S",
                   help="episode length, s (default: the task's max_steps * dt = 30 s)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override an env option of the task (VALUE parsed as JSON, e.g. "
                        "u_sat=60 or mass_range=[0.8,1.2]); repeatable")
    add_trust_arg(p)


def add_trust_arg(p: argparse.ArgumentParser) -> None:
    """``--trust-pickle``: saved SB3 models may be unpickled (evaluate, sweep, replay)."""
    p.add_argument("--trust-pickle", action="store_true",
                   help="allow loading saved SB3 models (model.zip, vecnormalize.pkl): they are "
                        "unpickled, which runs any code they hold; only for files from a source "
                        "you trust (MLP policy.npz runs never need it)")


def check_rollout_args(args: argparse.Namespace) -> dict:
    """The checks :func:`add_rollout_args` (and ``--plots``, ``--progress``) need before any
    work; returns the ``--set`` options."""
    if args.labels is not None and len(args.labels) != len(args.policies):
        args.parser.error(f"argument --labels: needs one name per policy ({len(args.policies)}), "
                          f"got {len(args.labels)}")
    options = parse_overrides(args)
    check_writable(args, "--out-dir", args.out_dir, directory=True)
    if args.plots:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            args.parser.error("argument --plots: needs matplotlib (pip install "
                              "'formation-env[plot]'); or pass --no-plots")
    args.show_progress = want_progress(args)
    return options


def _add_evaluate(sub) -> None:
    from .evaluation import ANALYTIC
    from .task_registry import task_names

    names = ", ".join(ANALYTIC)
    p = sub.add_parser(
        "evaluate",
        help="evaluate policies (analytic controllers, saved SB3 models, your own) on held-out "
             "seeds",
        description="Run each policy on the same held-out seeds of a scenario and write a "
                    "markdown and CSV table (final RMS/max distance error, 2% settling time, "
                    "control energy, peak constraint force, success rate; means with 95% "
                    f"intervals) and plots. Policies: zero, {names} (continuous-time, inside "
                    "the integrator, on the true state: privileged), sampled:<name> (the same "
                    "controller sampled at the control rate from the agents' observations), "
                    "policy:<name>[@<dt>] (distributed "
                    "force-mode policies), a saved model (formation_env.saved: a run directory, "
                    "or its model.zip with model.json next to it; an SB3 model.zip unpickles and "
                    "needs --trust-pickle), or module:function (e.g. "
                    "mypkg.policies:make_policy; any other policy: RLlib, TorchRL, your own): "
                    "function(env) is called once per episode with a FormationParallelEnv of "
                    "the scenario and returns a policy with act(observations) -> actions, or a "
                    "callable; observations are a dict {agent: array} as the ParallelEnv gives "
                    "them, actions a dict {agent: array of the agent's action size} in [-1, 1]. "
                    "Its env options are the scenario's, plus function.interface if set (a dict "
                    "of interface options, e.g. {\"action_mode\": \"residual\"}); see "
                    "formation_env.evaluation.",
    )
    p.add_argument("--scenario", "--task", type=scenario_name, default=None,
                   help=f"a task ({', '.join(task_names())}) (default: the training task of "
                        "the saved models among --policies, else paper_tetrahedron; a saved "
                        "model evaluated on another task is reported on stderr)")
    p.add_argument("--policies", nargs="+", default=["zero", "adaptive", "ida-pbc", "gradient"],
                   metavar="SPEC",
                   help=f"policy specs: zero, {names} (privileged continuous-time "
                        "controllers), sampled:<name> (the same controller sampled at the "
                        f"control rate from the agents' observations; name one of {names}), "
                        "policy:<name>[@<dt>], a saved model's run "
                        "directory or model.zip, or module:function (default: %(default)s)")
    add_rollout_args(p, seeds=100)
    p.add_argument("--out-dir", type=path_arg, default=Path("results/eval"),
                   help="directory for results.md/.csv, episodes.csv and plots "
                        "(default: %(default)s)")
    p.add_argument("--markdown", type=path_arg, default=None, metavar="PATH",
                   help="also write the markdown table to this file")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                   help="write error_vs_time.png and trajectories.png (needs matplotlib)")
    add_progress_arg(p)
    p.set_defaults(func=_cmd_evaluate, check=_check_evaluate, parser=p)


EVAL_FLAGS = {"policies": "--policies", "scenario": "--scenario", "options": "--set",
              "n_seeds": "--seeds", "seed_start": "--seed-start", "tol": "--tol",
              "t_final": "--t-final", "labels": "--labels"}
"""Parameter of :func:`~formation_env.evaluation.plan_evaluation` -> its command-line flag."""


def parse_overrides(args: argparse.Namespace) -> dict:
    """The ``--set KEY=VALUE`` items as env options (VALUE as JSON, else as a string).

    The values are checked by :func:`~formation_env.evaluation.plan_evaluation`, one by one (so
    that an error names the option; JSON ``Infinity``/``NaN`` are rejected there).
    """
    options = {}
    for item in args.overrides:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            args.parser.error(f"argument --set: expected KEY=VALUE, got {item!r}")
        try:
            val = json.loads(value)
        except json.JSONDecodeError:
            val = value
        except RecursionError:
            args.parser.error(f"argument --set: {key}: the value is nested too deeply")
        except ValueError as exc:  # an integer of more than 4300 digits
            args.parser.error(f"argument --set: {key}: {str(exc).split(';')[0]}")
        options[key] = tuple(val) if isinstance(val, list) else val
    return options


def resolve_task(args: argparse.Namespace, fallback: str, flag: str = "--task") -> None:
    """Set ``args.scenario`` when not given: the saved models' training task, else ``fallback``
    (an error naming ``flag`` if the saved models were trained on different tasks). Each saved
    model evaluated on another task than its training task adds a line to ``args.note``, which
    :func:`main` prints on stderr once every argument has been checked."""
    from .evaluation import EvalInputError, saved_model_task, saved_model_tasks

    policies = args.policies if isinstance(args.policies, list) else [args.policies]
    try:
        if args.scenario is None:
            args.scenario = saved_model_task(policies) or fallback
            return
        trained = saved_model_tasks(policies)
    except EvalInputError as exc:
        args.parser.error(f"argument {flag if exc.argument == 'scenario' else '--policies'}: "
                          f"{exc}")
    notes = [f"{args.parser.prog}: note: the saved model {spec} was trained on {task!r}, "
             f"evaluated on {args.scenario!r}"
             for task, spec in trained.items() if task != args.scenario]
    if notes:
        args.note = "\n".join(notes)


def _check_evaluate(args: argparse.Namespace) -> None:
    from .evaluation import DEFAULT_TASK, EvalInputError, output_files, plan_evaluation

    resolve_task(args, DEFAULT_TASK, "--scenario")
    options = check_rollout_args(args)
    check_writable(args, "--markdown", args.markdown)
    if args.markdown is not None:
        clash = [f for f in output_files(args.out_dir, args.plots)
                 if f.resolve() == args.markdown.resolve()]
        if clash:
            args.parser.error(f"argument --markdown: {args.markdown} is also written as "
                              f"{clash[0].name} of --out-dir {args.out_dir}; give another path")
    try:
        args.plan = plan_evaluation(args.policies, args.scenario, n_seeds=args.seeds,
                                    seed_start=args.seed_start, tol=args.tol, options=options,
                                    t_final=args.t_final, labels=args.labels,
                                    trust=args.trust_pickle)
    except EvalInputError as exc:
        args.parser.error(f"argument {EVAL_FLAGS.get(exc.argument, exc.argument)}: {exc}")
    except ImportError as exc:  # a saved model without stable-baselines3
        args.parser.error(f"argument --policies: {exc}")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import shlex

    from .evaluation import PolicyError, run_plan

    t0 = time.perf_counter()
    try:
        result = run_plan(args.plan, progress=args.show_progress)
    except PolicyError as exc:  # the user's policy failed after its check: one line, no results
        print(f"{PROG} evaluate: error: {exc}", file=sys.stderr)
        return 1
    cmd = ["evaluate", "--scenario", args.scenario, "--seeds", str(args.seeds), "--seed-start",
           str(args.seed_start), "--tol", f"{args.tol:g}", "--policies", *args.policies]
    cmd += ["--labels", *args.labels] if args.labels else []
    cmd += [f"--set={item}" for item in args.overrides]
    cmd += ["--t-final", f"{args.t_final:g}"] if args.t_final is not None else []
    cmd += ["--trust-pickle"] if args.trust_pickle else []
    result.command = f"{PROG} " + shlex.join(cmd)
    try:
        files = result.write(args.out_dir, plots=args.plots)
    except OSError as exc:
        args.parser.error(f"argument --out-dir: cannot write to {args.out_dir}: {exc}")
    text = result.markdown()
    if args.markdown is not None:
        try:
            args.markdown.parent.mkdir(parents=True, exist_ok=True)
            args.markdown.write_text(text)
        except OSError as exc:
            args.parser.error(f"argument --markdown: cannot write {args.markdown}: {exc}")
        files.append(args.markdown)
    print(text)
    print(f"wrote {len(files)} files ({', '.join(str(f) for f in files)}) in "
          f"{time.perf_counter() - t0:.1f} s")
    return 0


def _add_sweep(sub) -> None:
    from .evaluation import ANALYTIC
    from .sweep import AXES

    p = sub.add_parser(
        "sweep",
        help="where analytic control breaks: every policy at every value of one axis",
        description="Evaluate every policy at every value of one axis (control rate, delays, "
                    "noise, dropout, actuator lag or limit, mass error) on the same held-out "
                    "seeds, and write sweep.csv (success with its Wilson interval, final max "
                    "error, 2% settling time, control energy, collisions, divergences) and one PNG per "
                    "metric. Policy specs as for evaluate; sampled:<name> is an analytic "
                    "controller with the agents' information (reference_input=measured); the "
                    "plain names are the privileged continuous-time ones.",
    )
    p.add_argument("--task", "--scenario", dest="scenario", type=scenario_name,
                   default=None, help=f"a task (default: the training task of the saved models "
                                      f"among --policies, else {SWEEP_DEFAULT_TASK}: its "
                                      "saturation, noise and randomised physics are where "
                                      "analytic control starts to break)")
    p.add_argument("--axis", choices=sorted(AXES), required=True, help="the swept quantity")
    p.add_argument("--values", nargs="+", type=finite_float, required=True, metavar="V",
                   help="the axis values, in the axis' unit (see formation_env.sweep)")
    p.add_argument("--policies", nargs="+", metavar="SPEC",
                   default=["sampled:adaptive", "sampled:ida-pbc", "sampled:gradient",
                            "adaptive"],
                   help=f"policy specs as for evaluate: zero, {', '.join(ANALYTIC)}, "
                        "sampled:<name>, policy:<name>[@<dt>], a saved model or module:function "
                        "(default: %(default)s)")
    add_rollout_args(p, seeds=50)
    p.add_argument("--out-dir", type=path_arg, default=Path("results/sweep"),
                   help="directory for sweep.csv and the plots (default: %(default)s)")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                   help="write one PNG per metric (needs matplotlib)")
    add_progress_arg(p)
    p.set_defaults(func=_cmd_sweep, check=_check_sweep, parser=p)


SWEEP_DEFAULT_TASK = "hard_tetrahedron"
"""The task of ``formation-env sweep`` when none is given and no saved model names one."""


def _check_sweep(args: argparse.Namespace) -> None:
    from .evaluation import EvalInputError
    from .sweep import plan_sweep

    resolve_task(args, SWEEP_DEFAULT_TASK)
    options = check_rollout_args(args)
    flags = {**EVAL_FLAGS, "axis": "--axis", "values": "--values"}
    try:
        args.plan = plan_sweep(args.scenario, args.axis, args.values, args.policies,
                               n_seeds=args.seeds, seed_start=args.seed_start, tol=args.tol,
                               options=options, labels=args.labels, t_final=args.t_final,
                               trust=args.trust_pickle)
    except EvalInputError as exc:
        args.parser.error(f"argument {flags.get(exc.argument, exc.argument)}: {exc}")
    except ImportError as exc:
        args.parser.error(f"argument --policies: {exc}")


def _cmd_sweep(args: argparse.Namespace) -> int:
    import shlex

    from .evaluation import PolicyError
    from .sweep import run_sweep

    t0 = time.perf_counter()
    try:
        res = run_sweep(args.plan, progress=args.show_progress)
    except PolicyError as exc:  # the user's policy failed after its check: one line, no results
        print(f"{PROG} sweep: error: {exc}", file=sys.stderr)
        return 1
    try:
        args.out_dir.mkdir(parents=True, exist_ok=True)
        files = [res.write_csv(args.out_dir / "sweep.csv")]
        if args.plots:
            files += res.plot(args.out_dir)
    except OSError as exc:
        args.parser.error(f"argument --out-dir: cannot write to {args.out_dir}: {exc}")
    cmd = ["sweep", "--task", args.scenario, "--axis", args.axis, "--values",
           *[f"{v:g}" for v in args.values], "--policies", *args.policies, "--seeds",
           str(args.seeds)]
    print(f"{PROG} " + shlex.join(cmd))
    print(f"{'policy':<22} {'value':>8} {'success':>8} {'final max (m)':>14} {'settling (s)':>12}"
          f" {'collisions':>10} {'diverged':>8}")
    for r in res.rows:
        print(f"{r['policy'][:22]:<22} {r['value']:>8g} {r['success']:>8.0%} "
              f"{r['final_max']:>14.4g} {r['settling']:>12.2f} {r['collisions']:>10d} "
              f"{r['diverged']:>8d}")
    print(f"wrote {len(files)} files to {args.out_dir} in {time.perf_counter() - t0:.1f} s")
    return 0


# --- replay ----------------------------------------------------------------------------------------


def _add_replay(sub) -> None:
    from .evaluation import ANALYTIC, EVAL_SEED_START
    from .replay import MAX_FRAMES

    p = sub.add_parser(
        "replay",
        help="an episode as one self-contained HTML page: rotate, zoom and scrub it in a browser",
        description="Write one HTML file (no network needed to open it) of an episode: the "
                    "agents in 3D (drag to rotate, wheel to zoom), the plane z = 0 of the planar "
                    "agents, edges coloured by their distance error, a time slider and play "
                    "button, the max distance error and the energies V, H against time. The "
                    "episode is either a record of `formation-env simulate` (give its .npz) or "
                    "one episode of a policy on a task and seed, as `formation-env evaluate` "
                    "runs it (give --policy).",
    )
    p.add_argument("npz", nargs="?", type=path_arg, default=None,
                   help="an .npz written by formation-env simulate (or give --policy)")
    p.add_argument("--policy", default=None, metavar="SPEC",
                   help=f"a policy spec as for evaluate: zero, {', '.join(ANALYTIC)}, "
                        "sampled:<name>, policy:<name>[@<dt>], a saved model's run directory or "
                        "model.zip (an SB3 one needs --trust-pickle), or module:function")
    p.add_argument("--task", "--scenario", dest="scenario", type=scenario_name, default=None,
                   help="the task of --policy (default: a saved model's training task, else "
                        "paper_tetrahedron)")
    p.add_argument("--seed", type=nonnegative_int, default=EVAL_SEED_START,
                   help="the episode's reset seed (default: %(default)s, the first held-out "
                        "seed of evaluate)")
    p.add_argument("--t-final", type=positive_float, default=None, metavar="S",
                   help="episode length, s (default: the task's max_steps * dt = 30 s)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override an env option of the task, as for evaluate; repeatable")
    p.add_argument("--max-frames", type=_int_at_least(2), default=MAX_FRAMES, metavar="K",
                   help="most frames in the page; a longer record is thinned "
                        "(default: %(default)s)")
    p.add_argument("--out", type=path_arg, default=None,
                   help="the HTML file (default: the .npz with .html, or episode.html)")
    add_trust_arg(p)
    p.set_defaults(func=_cmd_replay, check=_check_replay, parser=p)


def _check_replay(args: argparse.Namespace) -> None:
    from .evaluation import DEFAULT_TASK, EvalInputError
    from .replay import from_simulation, record_episode

    if (args.npz is None) == (args.policy is None):
        args.parser.error("give either a simulate .npz or --policy SPEC (not both), got "
                          + ("neither" if args.npz is None else f"{args.npz} and --policy "
                             f"{args.policy}"))
    if args.npz is not None:
        for flag, given in (("--task", args.scenario is not None), ("--set", args.overrides),
                            ("--t-final", args.t_final is not None),
                            ("--trust-pickle", args.trust_pickle)):
            if given:
                args.parser.error(f"argument {flag}: applies to --policy only; a simulate .npz "
                                  "holds its own scenario and horizon")
    out = args.out
    if out is None:
        out = args.npz.with_suffix(".html") if args.npz is not None else Path("episode.html")
    check_writable(args, "--out", out)
    args.out_file = out
    if args.npz is not None:
        try:
            args.recording = from_simulation(args.npz)
        except (OSError, ValueError) as exc:
            args.parser.error(f"argument npz: {exc}")
        return
    options = parse_overrides(args)
    args.policies = [args.policy]
    resolve_task(args, DEFAULT_TASK)
    scenario = args.scenario
    flags = {**EVAL_FLAGS, "policies": "--policy", "seed_start": "--seed", "scenario": "--task"}
    try:
        args.recording = record_episode(args.policy, scenario, args.seed, options=options,
                                        t_final=args.t_final, trust=args.trust_pickle)
    except EvalInputError as exc:
        args.parser.error(f"argument {flags.get(exc.argument, exc.argument)}: {exc}")
    except ImportError as exc:
        args.parser.error(f"argument --policy: {exc}")


def _cmd_replay(args: argparse.Namespace) -> int:
    from .replay import write_html

    rec = args.recording
    try:
        path = write_html(rec, args.out_file, max_frames=args.max_frames)
    except OSError as exc:
        args.parser.error(f"argument --out: cannot write {args.out_file}: {exc.strerror or exc}")
    shown = rec.thinned(args.max_frames).n_frames
    print(f"{rec.title}: {rec.n_frames} samples over {float(rec.t[-1] - rec.t[0]):.2f} s, "
          f"{shown} frames in the page")
    print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB); open it in a browser")
    return 0


# --- entry point -----------------------------------------------------------------------------------

def _add_benchmark(sub) -> None:
    p = sub.add_parser(
        "benchmark",
        help="throughput side by side with MPE2, VMAS and JaxMARL (peers optional)",
        description="Median env-steps/s of the ParallelEnv, the batched VecEnv and large "
                    "formations, with the peers measured in the same run when installed. "
                    "Same as python benchmarks/throughput.py.",
    )
    p.add_argument("--quick", action="store_true", help="few steps: a smoke run")
    p.add_argument("--repeats", type=bench_repeats, default=3,
                   help=f"timed repeats, 1 to {BENCH_MAX_REPEATS} (median reported; default: "
                        "%(default)s)")
    p.add_argument("--no-peers", action="store_true", help="measure formation_env only")
    p.add_argument("--json", type=path_arg, help="also write the raw results to this file")
    p.set_defaults(func=_cmd_benchmark, check=_check_benchmark, parser=p)


def _check_benchmark(args: argparse.Namespace) -> None:
    check_writable(args, "--json", args.json)


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from .lab import benchmark

    argv = ["--repeats", str(args.repeats)] + (["--quick"] if args.quick else []) + (
        ["--no-peers"] if args.no_peers else []) + (["--json", str(args.json)] if args.json
                                                    else [])
    return benchmark.main(argv)


def _add_tasks(sub) -> None:
    p = sub.add_parser(
        "tasks",
        help="list the registered tasks (name, agents, action dimensions, edges, RK4 substeps, "
             "default options)",
        description="Every task of the task registry (formation_env.task_registry), as a table: "
                    "name, agents (planar+free), action dimensions, edges, RK4 substeps by "
                    "reference and default options. --markdown adds each task's Gymnasium ids "
                    "and description.",
    )
    p.add_argument("--markdown", action="store_true",
                   help="a markdown table, with the Gymnasium ids and a description per task")
    p.set_defaults(func=_cmd_tasks, parser=p)


def _cmd_tasks(args: argparse.Namespace) -> int:
    from .task_registry import describe, task_names

    rows = [describe(n) for n in task_names() if n != "random_<N>"]

    def opts(r):
        return ", ".join(f"{k}={v}" for k, v in r["options"].items()) or "-"

    def subs(r):  # RK4 substeps by reference: adaptive/ida-pbc/gradient
        return "/".join(str(r["substeps"].get(k, "-")) for k in ("adaptive", "ida-pbc", "gradient"))

    if args.markdown:
        print("| task | agents (planar+free) | action dims | edges | RK4 substeps (adaptive/"
              "ida-pbc/gradient) | default options | Gymnasium ids | description |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| `{r['name']}` | {r['agents']} ({r['planar']}+{r['free']}) | {r['dims']} | "
                  f"{r['edges']} | {subs(r)} | {opts(r)} | "
                  f"{', '.join(f'`{i}`' for i in r['gym_ids'])} | {r['doc']} |")
    else:
        print(f"{'task':<18} {'agents':>9} {'dims':>4} {'edges':>5} {'substeps':>8}  options")
        for r in rows:
            agents = f"{r['planar']}+{r['free']}"
            print(f"{r['name']:<18} {agents:>9} {r['dims']:>4} {r['edges']:>5} {subs(r):>8}  "
                  f"{opts(r)}")
    print("substeps: RK4 substeps per control period with the adaptive/ida-pbc/gradient "
          "reference (ids -v2; -v1 and -v0: 5)")
    print("random_<N>: a seeded random minimally rigid framework of N agents (N >= 2)")
    return 0


SUBCOMMANDS: list[Callable] = [_add_tasks, _add_simulate, _add_reproduce, _add_evaluate,
                               _add_sweep, _add_benchmark, _add_replay]
"""Parser builders, one per subcommand, in the order ``--help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand of :data:`SUBCOMMANDS`."""
    from . import __version__

    parser = Parser(
        prog=PROG,
        description="Formation control of port-Hamiltonian point masses in mixed 2D/3D space.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(title="commands", dest="command", metavar="COMMAND")
    sub.required = True
    for add in SUBCOMMANDS:
        add(sub)
    return parser


USER_ERRORS = (ValueError, TypeError, OSError)
"""What checking the arguments may raise on bad input (then: one line, exit status 2)."""


def main(argv: list[str] | None = None) -> int:
    """Run ``formation-env`` with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Bad arguments exit with status 2 (SystemExit) and one line on stderr, before any work.
    """
    args = build_parser().parse_args(argv)
    check = getattr(args, "check", None)
    try:
        if check is not None:
            try:
                check(args)
            except USER_ERRORS as exc:  # a check that raised instead of calling parser.error
                args.parser.error(str(exc) or type(exc).__name__)
        if getattr(args, "note", None):  # about good arguments: after the checks
            print(args.note, file=sys.stderr)
        return int(args.func(args) or 0)
    except BrokenPipeError:
        return _closed_stdout()


def _closed_stdout() -> int:
    """The reader of stdout went away (``formation-env tasks | head``): stop quietly, as CLI tools
    do on SIGPIPE, with exit status 128 + SIGPIPE. Python ignores SIGPIPE and raises
    BrokenPipeError instead; stdout is pointed at /dev/null so that flushing it at exit does not
    raise again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout without a file descriptor (captured)
        pass
    finally:
        os.close(devnull)
    return 128 + 13  # SIGPIPE is 13 on every POSIX system


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
