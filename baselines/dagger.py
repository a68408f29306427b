"""DAgger: a decentralized policy imitating an analytic controller, on the agents' information.

The student is the decentralized network of :mod:`baselines.vec_ppo` (``--view grouped``: one
tanh MLP per agent kind, each agent on its **own observation**), trained by supervised learning
on the actions of a teacher, a registered controller (:data:`formation_env.core.controllers.
CONTROLLERS`), in the states the student itself visits (Ross, Gordon & Bagnell, 2011):

1. roll out B formations of the native vector env; in each control period every formation is
   driven by the teacher with probability ``beta`` and by the student otherwise (``beta`` is 1
   in the first round, then ``beta_decay`` times the last);
2. label every visited observation with the teacher's force there (``u_ref / u_max``, clipped
   to [-1, 1]: the student acts in ``action_mode="force"``);
3. fit the student to everything gathered so far (``--fit-steps`` minibatches); validate it
   on ``--val-seeds``; repeat. The round with the best validation success (then the smallest
   final error) is the one saved; the held-out seeds never choose.

The teacher runs as the env's residual base (``action_mode="residual"`` with ``reference=
--teacher``, ``obs_u_ref=True``), so its internal state (an integral, an estimate) follows the
trajectory that is executed, and the label is the force the base would apply in that period. The
student never sees the ``u_ref`` block: its input is exactly the observation of the force-mode
env it is evaluated on (checked at start). With ``--teacher-input measured`` (the default) the
teacher acts on the agents' sampled observations, so the whole pipeline uses the agents'
information only; ``--teacher-input true`` gives the teacher the true state: the student is
then **privileged-taught** and its label says so.

    python -m baselines.dagger --task tetrahedron --teacher pid --seed 0
    python -m baselines.dagger --task digital_tetrahedron --teacher pid --seed 0

Outputs in ``runs/<task>__dagger__<seed>__<time>/``: ``curve.csv`` (validation success, final
max error and return against env steps and training wall time), ``model.json`` +
``policy.npz`` (:mod:`formation_env.saved`, MLP backend: ``formation-env evaluate --policies
<run>`` loads it; ``baselines/vec_ppo.py --init-from <run>`` fine-tunes it with PPO) and
``summary.json`` (with the steps and seconds to ``--target`` validation success). Env steps count
formation-steps (one control period of one formation), as :mod:`baselines.vec_ppo` does.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

if not __package__:  # run as a file: the imports below are the package's
    sys.exit("run it as a module, from the repository root: python -m baselines.dagger")

from baselines.common import (
    EnvId,
    TaskName,
    resolve_task,
    run_cli,
    run_dir,
    seed_everything,
)
from baselines.vec_ppo import (
    SUCCESS_TOL,
    VAL_SEED_START,
    NetRunner,
    _env_value,
    export_net,
    make_net,
)

DEFAULT_TASK = "tetrahedron"


@dataclass
class Args:
    env: EnvId = None
    """a registered Gymnasium id (its task and options); default: --task"""
    task: TaskName = None
    """task name (formation-env tasks lists them); default: tetrahedron"""
    teacher: str = "pid"
    """the teacher: a registered controller (formation-env controllers lists them)"""
    teacher_input: Literal["measured", "true"] = "measured"
    """measured: the teacher acts on the agents' sampled observations (equal information);
    true: on the true state (a privileged teacher; the student is labelled so)"""
    env_kwargs: dict[str, str] = field(default_factory=dict)
    """env options on top of the id's / task's, as name value pairs"""
    seed: int = 0
    """seed of the networks, the rollouts' resets and the teacher/student mixing"""
    num_envs: int = 64
    """formations stepped at once"""
    rounds: int = 6
    """DAgger rounds (rollouts, then a fit on all the data so far)"""
    steps_per_round: int = 25_000
    """formation-steps gathered per round"""
    beta_decay: float = 0.5
    """the teacher's share of a round's control periods is this times the last round's (1 at
    first)"""
    fit_steps: int = 1500
    """gradient steps per round and agent kind, on minibatches drawn from all the data so far"""
    batch_size: int = 2048
    """agent-samples per gradient step"""
    learning_rate: float = 1e-3
    """Adam's step size"""
    net_arch: tuple[int, ...] = (128, 128)
    """hidden layers of each kind's network (as vec_ppo's, so that --init-from can load it)"""
    val_seeds: int = 20
    """validation episodes after each round (seeds 5000 and up)"""
    eval_seeds: int = 100
    """held-out episodes at the end (seeds 10000 and up, beside the teacher); 0: none"""
    target: float = 0.9
    """validation success whose first crossing is reported (steps and seconds)"""
    time_limit_s: float | None = None
    """stop after the round in which training wall time passes this"""
    torch_threads: int = 1
    """torch's intra-op threads"""
    runs: str = "runs"
    """root of the run directories"""
    label: str | None = None
    """label of the learned row (default: 'DAgger (<teacher>)')"""


def _student_columns(task, layout_force) -> dict[str, np.ndarray]:
    """Per agent kind: the columns of the teacher env's grouped observation that the student
    sees (all but ``u_ref``), checked against the force-mode env's layout."""
    from formation_env.saved import _kind_groups

    cols = {}
    for kind, idx in _kind_groups(task).items():
        keep = None
        for i in idx:
            entries = task.layout.entries(i)
            u = task.layout.find(i, "u_ref")
            mine = np.array([c for c in range(len(entries)) if not (u.offset <= c < u.stop)])
            if [entries[c] for c in mine] != layout_force.entries(i):
                raise RuntimeError(f"agent {task.names[i]}: the teacher env's observation less "
                                   "u_ref differs from the force-mode env's; the student would "
                                   "be trained on another input")
            if keep is not None and not np.array_equal(keep, mine):
                raise RuntimeError(f"agents of kind {kind!r} have different observation layouts")
            keep = mine
        cols[kind] = keep
    return cols


def main(args: Args) -> dict:
    import torch

    from formation_env.core.controllers import CONTROLLERS
    from formation_env.envs.task import EnvConfig, FormationTask
    from formation_env.envs.vector import FormationVectorEnv
    from formation_env.evaluation import INTEGRATOR_OPTIONS, rollout

    if args.teacher not in CONTROLLERS:
        raise ValueError(f"--teacher must be one of {tuple(CONTROLLERS)}, got {args.teacher!r}")
    for name in ("num_envs", "rounds", "steps_per_round", "fit_steps", "batch_size"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0.0 <= args.beta_decay <= 1.0:
        raise ValueError(f"--beta-decay must be in [0, 1], got {args.beta_decay}")
    task_name, options = resolve_task(args.env, args.task, DEFAULT_TASK)
    options.update({k: _env_value(v) for k, v in args.env_kwargs.items()})
    options["action_mode"] = "force"
    for key in ("reference", "reference_input", "obs_u_ref", "residual_scale"):
        options.pop(key, None)
    try:
        cfg = EnvConfig.make(task_name, **options)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--env-kwargs: {exc}") from None
    # the teacher's env: the same task, the teacher as the residual base, its force observed;
    # the residual can express any force in [-u_max, u_max] on top of any base force
    teacher_opts = {**options, "action_mode": "residual", "reference": args.teacher,
                    "reference_input": args.teacher_input, "obs_u_ref": True,
                    "residual_scale": 1e6}
    seed_everything(args.seed, args.torch_threads)
    B = args.num_envs
    env = FormationVectorEnv(B, task_name, view="grouped", autoreset_mode="SameStep",
                             **teacher_opts)
    task = env.task
    # the student integrates as its teacher's env does (the force mode's default substeps follow
    # the default reference, not the teacher)
    options.update({k: getattr(task.config, k) for k in INTEGRATOR_OPTIONS})
    force_task = FormationTask(EnvConfig.make(task_name, **options))
    cols = _student_columns(task, force_task.layout)
    groups = dict(env.groups)
    # (every agent of a kind has the same layout: checked by _student_columns)
    u_at = {k: task.layout.find(int(idx[0]), "u_ref").offset for k, idx in groups.items()}
    act_dim = {k: env.single_action_space[k].shape[1] for k in groups}
    obs_dim = {k: cols[k].size for k in groups}
    u_max, scale = cfg.u_max, task.config.residual_scale
    privileged = args.teacher_input == "true"
    label = args.label or (f"DAgger ({args.teacher}{', privileged teacher' if privileged else ''})")
    nets = {k: make_net(obs_dim[k], act_dim[k], args.net_arch, 1.0) for k in groups}
    opts = {k: torch.optim.Adam(nets[k].parameters(), lr=args.learning_rate) for k in groups}
    data_x = {k: [] for k in groups}
    data_y = {k: [] for k in groups}
    out = run_dir(args.runs, task_name, "dagger", args.seed)
    curve_f = open(out / "curve.csv", "w", newline="")
    curve = csv.writer(curve_f)
    curve.writerow(["round", "env_steps", "wall_s", "beta", "samples", "fit_loss",
                    "val_success", "val_final_max", "val_return"])
    val_list = list(range(VAL_SEED_START, VAL_SEED_START + args.val_seeds))
    t_final = cfg.max_steps * cfg.dt
    rng = np.random.default_rng(args.seed)

    def layers():
        return {k: export_net(n) for k, n in nets.items()}

    def student(obs_k: dict) -> dict:
        with torch.no_grad():
            return {k: np.clip(nets[k](torch.as_tensor(obs_k[k])).numpy(), -1.0, 1.0)
                    for k in groups}

    print(f"run directory: {out}\nteacher: {args.teacher} ({args.teacher_input} input)",
          flush=True)
    obs, _ = env.reset(seed=args.seed * 100_003)
    steps, train_wall, beta = 0, 0.0, 1.0
    hit, best = None, None  # best: (success, -final max error, round, networks)
    per_round = max(1, args.steps_per_round // B)
    for rnd in range(args.rounds):
        t0 = time.perf_counter()
        for _ in range(per_round):
            s_obs = {k: obs[k][..., cols[k]] for k in groups}
            u_ref = {k: obs[k][..., u_at[k]:u_at[k] + act_dim[k]].astype(np.float64)
                     for k in groups}
            for k in groups:
                data_x[k].append(s_obs[k].reshape(-1, obs_dim[k]))
                data_y[k].append(np.clip(u_ref[k] / u_max, -1.0, 1.0)
                                 .reshape(-1, act_dim[k]).astype(np.float32))
            by_teacher = rng.random(B) < beta
            a_student = student(s_obs) if beta < 1.0 else None
            actions = {}
            for k in groups:
                res = np.zeros((B, groups[k].size, act_dim[k]))
                if a_student is not None:
                    res = (a_student[k] * u_max - u_ref[k]) / scale
                res[by_teacher] = 0.0
                actions[k] = res.astype(np.float32)
            obs, _, _, _, _ = env.step(actions)
            steps += B
        loss = 0.0
        for k in groups:
            x = torch.as_tensor(np.concatenate(data_x[k]))
            y = torch.as_tensor(np.concatenate(data_y[k]))
            n = x.shape[0]
            g = torch.Generator().manual_seed(args.seed * 1_000 + rnd)
            for _ in range(args.fit_steps):
                j = torch.randint(n, (min(args.batch_size, n),), generator=g)
                err = ((nets[k](x[j]) - y[j]) ** 2).mean()
                opts[k].zero_grad()
                err.backward()
                opts[k].step()
            with torch.no_grad():
                loss += float(((nets[k](x) - y) ** 2).mean())
        train_wall += time.perf_counter() - t0
        samples = sum(sum(a.shape[0] for a in data_x[k]) for k in groups)
        row = (float("nan"),) * 3
        if val_list:
            ep = rollout(NetRunner(label, "grouped", {k: v for k, v in options.items()
                                                      if k != "max_steps"}, layers()),
                         task_name, val_list, t_final)
            row = (float(ep.metrics["success"].mean()), float(ep.metrics["final_max"].mean()),
                   float(ep.metrics["return"].mean()))
            if hit is None and row[0] >= args.target:
                hit = (steps, train_wall)
            if best is None or (row[0], -row[1]) > best[:2]:
                best = (row[0], -row[1], rnd, layers())
        curve.writerow([rnd, steps, f"{train_wall:.2f}", f"{beta:.4g}", samples, f"{loss:.4g}",
                        f"{row[0]:.4f}", f"{row[1]:.5g}", f"{row[2]:.3f}"])
        curve_f.flush()
        print(f"round {rnd}  steps {steps:>8,}  wall {train_wall:6.1f} s  beta {beta:.3f}  "
              f"fit mse {loss:.2e}  validation success {row[0]:.0%}  final max err "
              f"{row[1]:.4f} m", flush=True)
        beta *= args.beta_decay
        if args.time_limit_s is not None and train_wall > args.time_limit_s:
            break
    curve_f.close()
    env.close()
    from formation_env.saved import save_mlp_policy

    # the round that did best on the validation seeds, else (no validation) the last
    kept, kept_round = (layers(), rnd) if best is None else (best[3], best[2])
    save_mlp_policy(kept, out, task=task_name, options=options, algo="dagger",
                    view="grouped", total_timesteps=steps,
                    extra={"args": asdict(args), "teacher": args.teacher,
                           "teacher_input": args.teacher_input, "privileged_teacher": privileged,
                           "train_wall_s": train_wall, "label": label,
                           "kept_round": kept_round})
    summary = {"task": task_name, "algo": "dagger", "label": label, "teacher": args.teacher,
               "teacher_input": args.teacher_input, "privileged_teacher": privileged,
               "options": options, "seed": args.seed, "env_steps": steps,
               "train_wall_s": train_wall, "target": args.target,
               "steps_to_target": None if hit is None else hit[0],
               "wall_s_to_target": None if hit is None else hit[1], "run_dir": str(out),
               "success_tol": SUCCESS_TOL, "kept_round": kept_round}
    if args.eval_seeds:
        from formation_env.evaluation import (
            plan_evaluation,
            run_plan,
            task_horizon,
            trained_integrator,
        )

        # the teacher integrates as the student does (the setting it recorded)
        teacher_spec = args.teacher if privileged else f"sampled:{args.teacher}"
        plan = plan_evaluation([teacher_spec, str(out)], task_name, n_seeds=args.eval_seeds,
                               t_final=task_horizon(task_name),
                               options=trained_integrator([out]))
        plan.runners[-1].label = label
        res = run_plan(plan)
        s = res.summaries[-1]
        summary["eval"] = {m: s[m] for m in ("success", "final_max", "settling", "return",
                                             "energy", "collisions", "diverged")}
        print(res.markdown())
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    print(f"time to {args.target:.0%} validation success: "
          + ("not reached" if hit is None else f"{hit[0]:,} env-steps, {hit[1]:.1f} s"))
    return summary


if __name__ == "__main__":
    run_cli(main, Args, "python -m baselines.dagger")
