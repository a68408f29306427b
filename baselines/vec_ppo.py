"""PPO on the native batched env: decentralized (one network per agent kind), centralized, residual.

One trainer for every learned row of the benchmark, all on
:class:`formation_env.envs.vector.FormationVectorEnv` (``autoreset_mode=SAME_STEP``; no per-env
Python loop, no SuperSuit):

- ``--view grouped`` (default): **decentralized PPO** with parameter sharing per agent kind
  (``planar``: 2 action dims, ``free``: 3): every agent acts on its **own observation** (its
  velocity and its neighbours' relative positions), and so does its critic, so the trained
  policy runs distributed: the learned counterpart of the paper's distributed controller.
- ``--view centralized``: **centralized PPO**, one network on the team's observation
  (every agent's, concatenated) acting for every agent.
- ``--residual`` (or a ``...Residual-v1`` id): the policy learns a correction on top of the
  adaptive controller (``action_mode="residual"``), its mean output initialised to zero, so the
  untrained policy *is* its base; ``--env-kwargs reference_input measured`` makes the base act
  on the agents' sampled observations (equal information) instead of the true state.

Hyperparameters come from an rl-zoo3-style yaml (``--hyperparams``, default
``baselines/hyperparams/<algo>.yml`` with algo ``ippo`` for the grouped view and ``ppo`` for the
centralized one), keyed by Gymnasium id; flags given on the command line override it.

    python -m baselines.vec_ppo --env formation_env/Tetrahedron-v1 --seed 0
    python -m baselines.vec_ppo --env formation_env/DigitalTetrahedronResidual-v1 \\
        --env-kwargs reference_input true
    python -m baselines.vec_ppo --view centralized --task tetrahedron --total-timesteps 200000

Outputs in ``runs/<task>__<algo>__<seed>__<time>/``: ``progress.csv`` (training episodes as they
end, from the env's own final infos: return, length, final max error, reason), ``curve.csv``
(the deterministic policy on ``--val-seeds`` validation seeds every ``--eval-every`` env steps:
success rate, final max error, return; against env steps and training wall time),
``model.json`` + ``policy.npz`` (:mod:`formation_env.saved`, MLP backend: ``formation-env
evaluate`` loads it without torch) and ``summary.json``. At the end the saved policy is evaluated
on held-out seeds (10000 and up, ``--eval-seeds``) beside the analytic controllers.
"""

from __future__ import annotations

import ast
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

if not __package__:  # run as a file: the imports below are the package's
    sys.exit("run it as a module, from the repository root: python -m baselines.vec_ppo")

from baselines.common import (
    EnvId,
    TaskName,
    resolve_task,
    run_cli,
    run_dir,
    seed_everything,
    show_progress,
)
from formation_env.core import checks

DEFAULT_TASK = "tetrahedron"
HYPERPARAMS = Path(__file__).resolve().parent / "hyperparams"
VAL_SEED_START = 5_000
"""First validation seed (learning curves); training uses seeds below it, the held-out test
evaluation 10000 and up."""
SUCCESS_TOL = 0.05
"""Success: final max distance error below this (m) and no collision (as formation-env
evaluate)."""


@dataclass
class Args:
    env: EnvId = None
    """a registered Gymnasium id (its task and options); default: --task"""
    task: TaskName = None
    """task name (formation-env tasks lists them); default: tetrahedron"""
    view: Literal["grouped", "centralized"] = "grouped"
    """grouped: decentralized, one network per agent kind on each agent's own observation;
    centralized: one network on the team's observation"""
    residual: bool = False
    """learn a residual on the adaptive controller (implied by a ...Residual-v1 --env)"""
    env_kwargs: dict[str, str] = field(default_factory=dict)
    """env options on top of the id's / task's, as name value pairs (e.g. --env-kwargs
    reference_input measured obs_noise 0.01)"""
    hyperparams: str | None = None
    """rl-zoo3-style yaml keyed by Gymnasium id (default baselines/hyperparams/<algo>.yml);
    'none': use the flags' defaults only"""
    seed: int = 0
    """seed of the networks and of the training episodes (seed * 100003 + b, ...)"""
    total_timesteps: int | None = None
    """formation-steps to train for (yaml n_timesteps; default 1e6)"""
    num_envs: int | None = None
    """formations stepped as one batch (yaml n_envs; default 64)"""
    num_steps: int | None = None
    """control periods per rollout and formation (yaml n_steps; default 128)"""
    learning_rate: float | None = None
    """Adam step size (constant; the yaml's learning_rate 'lin_<x>' anneals it linearly from x
    to 0; default lin_3e-4)"""
    batch_size: int | None = None
    """minibatch size in agent-samples (yaml batch_size; default: each network's rollout / 8)"""
    n_epochs: int | None = None
    """epochs per rollout (yaml n_epochs; default 5)"""
    gamma: float | None = None
    """discount factor (default 0.99)"""
    gae_lambda: float | None = None
    """GAE lambda (default 0.95)"""
    clip_range: float | None = None
    """PPO clip range (default 0.2)"""
    ent_coef: float | None = None
    """entropy bonus (default 0)"""
    vf_coef: float | None = None
    """value loss weight (default 0.5)"""
    max_grad_norm: float | None = None
    """gradient clipping norm (default 0.5)"""
    net_arch: tuple[int, ...] | None = None
    """hidden layers of every actor and critic (yaml policy_kwargs net_arch; default 128 128)"""
    log_std_init: float | None = None
    """initial log standard deviation (yaml policy_kwargs; default -1, residual -2)"""
    warmup_updates: int | None = None
    """residual: updates during which only the critic learns (default 0)"""
    torch_threads: int = 1
    """torch threads"""
    eval_every: int = 250_000
    """env steps between learning-curve points (the deterministic policy on --val-seeds)"""
    val_seeds: int = 32
    """validation seeds (5000 and up) of each learning-curve point; 0: no curve"""
    eval_seeds: int = 100
    """held-out seeds (10000 and up) of the final evaluation; 0 skips it"""
    compare: tuple[str, ...] = ("zero", "sampled:pid", "sampled:adaptive-zoh", "sampled:adaptive",
                                "sampled:ida-pbc", "sampled:gradient", "pid", "adaptive",
                                "ida-pbc", "gradient")
    """policy specs evaluated on the same seeds beside the trained policy (formation-env
    evaluate's specs; the plain analytic names are privileged)"""
    results_dir: str | None = None
    """write the final comparison (results.md, results.csv, episodes.csv) here (default: the run
    directory's heldout/)"""
    progress: bool = True
    """a tqdm bar over env steps on stderr when it is a terminal (--no-progress: none)"""
    time_limit_min: float | None = None
    """stop after this many minutes of training (the run is saved as it is)"""
    runs: str = "runs"
    """root directory of the run directories"""
    label: str | None = None
    """the policy's label in the tables (default: from the algo)"""
    init_from: str | None = None
    """a saved grouped MLP policy (run directory, e.g. of baselines/dagger.py) whose networks
    start the actors (PPO fine-tuning); its task's observations and its hidden layers must
    match. Unless set, the log std then starts at -3 and the first 5 updates train the critic
    only"""


DEFAULTS = dict(total_timesteps=1_000_000, num_envs=64, num_steps=128, learning_rate="lin_3e-4",
                batch_size=None, n_epochs=5, gamma=0.99, gae_lambda=0.95, clip_range=0.2,
                ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, net_arch=(128, 128),
                log_std_init=None, warmup_updates=0)
YAML_KEYS = {"n_timesteps": "total_timesteps", "n_envs": "num_envs", "n_steps": "num_steps",
             "learning_rate": "learning_rate", "batch_size": "batch_size", "n_epochs": "n_epochs",
             "gamma": "gamma", "gae_lambda": "gae_lambda", "clip_range": "clip_range",
             "ent_coef": "ent_coef", "vf_coef": "vf_coef", "max_grad_norm": "max_grad_norm",
             "warmup_updates": "warmup_updates"}
"""rl-zoo3 names of the yaml -> this trainer's; plus ``policy_kwargs`` (``net_arch``,
``log_std_init``), ``env_kwargs`` and ``policy`` (ignored: always an MLP)."""


def _policy_kwargs(v, where: str) -> dict:
    """rl-zoo3 writes policy_kwargs as a string ``"dict(net_arch=[128, 128], ...)"``."""
    if isinstance(v, dict):
        return dict(v)
    try:
        call = ast.parse(str(v), mode="eval").body
        if not (isinstance(call, ast.Call) and getattr(call.func, "id", None) == "dict"
                and not call.args):
            raise ValueError
        return {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}
    except (SyntaxError, ValueError):
        raise ValueError(f"{where}: policy_kwargs must be a mapping or 'dict(key=literal, ...)', "
                         f"got {v!r}") from None


def algo_name(view: str, residual: bool) -> str:
    return ("r" if residual else "") + ("ippo" if view == "grouped" else "ppo")


def hyperparameters(args: Args, env_id: str, algo_file: str) -> tuple[dict, dict, str | None]:
    """(resolved hyperparameters, env kwargs from the yaml, the yaml file used): defaults, then
    the yaml entry of ``env_id``, then every flag given."""
    hp, env_kwargs, used = dict(DEFAULTS), {}, None
    path = args.hyperparams
    if path != "none":
        path = Path(path) if path else HYPERPARAMS / f"{algo_file}.yml"
        if args.hyperparams and not path.is_file():
            raise ValueError(f"--hyperparams: no such file {str(path)!r}")
        if path.is_file():
            import yaml

            try:
                table = yaml.safe_load(path.read_text()) or {}
            except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
                raise ValueError(f"--hyperparams {path}: cannot read it as yaml "
                                 f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
            if not isinstance(table, dict):
                raise ValueError(f"--hyperparams {path}: must map Gymnasium ids to "
                                 f"hyperparameters")
            entry = table.get(env_id)
            if entry is not None:
                used = f"{path}:{env_id}"
                where = f"{path} [{env_id}]"
                if not isinstance(entry, dict):
                    raise ValueError(f"{where}: must map hyperparameter names to values, got "
                                     f"{type(entry).__name__}")
                for key, value in entry.items():
                    if key in YAML_KEYS:
                        hp[YAML_KEYS[key]] = value
                    elif key == "policy_kwargs":
                        pk = _policy_kwargs(value, where)
                        bad = set(pk) - {"net_arch", "log_std_init"}
                        if bad:
                            raise ValueError(f"{where}: policy_kwargs {sorted(bad)} are not "
                                             "supported (net_arch, log_std_init are)")
                        if "net_arch" in pk:
                            hp["net_arch"] = pk["net_arch"]
                        if "log_std_init" in pk:
                            hp["log_std_init"] = pk["log_std_init"]
                    elif key == "env_kwargs":
                        if not isinstance(value, dict):
                            raise ValueError(f"{where}: env_kwargs must be a mapping, got "
                                             f"{value!r}")
                        env_kwargs = dict(value)
                    elif key != "policy":
                        raise ValueError(f"{where}: unknown hyperparameter {key!r}; known: "
                                         f"{sorted([*YAML_KEYS, 'policy_kwargs', 'env_kwargs'])}")
    source = {key: (f"{used} {yaml_key}" if used else key)
              for yaml_key, key in YAML_KEYS.items()}
    source.update(net_arch=f"{used} net_arch" if used else "net_arch",
                  log_std_init=f"{used} log_std_init" if used else "log_std_init")
    for key in DEFAULTS:
        v = getattr(args, key)
        if v is not None:
            hp[key] = v
            source[key] = f"--{key.replace('_', '-')}"
    lr = hp["learning_rate"]
    hp["lr_schedule"] = "constant"
    if isinstance(lr, str):  # rl-zoo3: 'lin_<x>' anneals linearly from x to 0
        try:
            if not lr.startswith("lin_"):
                raise ValueError
            lr = float(lr[4:])
        except ValueError:
            raise ValueError(f"learning_rate must be a number or 'lin_<number>', "
                             f"got {lr!r}") from None
        hp["lr_schedule"] = "linear"
    hp["learning_rate"] = lr
    try:  # a value of the wrong kind is bad input too: reported like one out of range
        check_hyperparameters(hp, source)
        checks.integer("--torch-threads", args.torch_threads, 1, 1024)
    except TypeError as exc:
        raise ValueError(str(exc)) from None
    return hp, env_kwargs, used


def check_hyperparameters(hp: dict, source: dict | None = None) -> None:
    """Every resolved hyperparameter of the right kind and in range (ValueError/TypeError naming
    where it came from: ``source`` maps a key to its flag or yaml entry), in place:
    ``total_timesteps`` may be an integral float (rl-zoo3 writes ``!!float 1e6``) and becomes an
    int; ``net_arch`` a tuple of ints."""
    source = source or {}

    def named(name):
        return source.get(name, name)

    tt = hp["total_timesteps"]
    if isinstance(tt, str):  # PyYAML reads 1e6 (no dot) as a string; rl-zoo3 accepts it
        try:
            tt = float(tt)
        except ValueError:
            pass
    if isinstance(tt, float) and math.isfinite(tt) and tt.is_integer():
        tt = int(tt)
    hp["total_timesteps"] = checks.integer(named("total_timesteps"), tt, 1, 10**12)
    hp["num_envs"] = checks.integer(named("num_envs"), hp["num_envs"], 1, 2**20)
    hp["num_steps"] = checks.integer(named("num_steps"), hp["num_steps"], 1, 10**6)
    if hp["batch_size"] is not None:
        hp["batch_size"] = checks.integer(named("batch_size"), hp["batch_size"], 1, 10**9)
    hp["n_epochs"] = checks.integer(named("n_epochs"), hp["n_epochs"], 1, 10**4)
    hp["warmup_updates"] = checks.integer(named("warmup_updates"), hp["warmup_updates"], 0,
                                          10**9)
    hp["learning_rate"] = checks.real(named("learning_rate"), hp["learning_rate"], 0.0, 1.0,
                                      lo_open=True)
    hp["gamma"] = checks.real(named("gamma"), hp["gamma"], 0.0, 1.0, lo_open=True)
    hp["gae_lambda"] = checks.real(named("gae_lambda"), hp["gae_lambda"], 0.0, 1.0)
    hp["clip_range"] = checks.real(named("clip_range"), hp["clip_range"], 0.0, 10.0,
                                   lo_open=True)
    for key in ("ent_coef", "vf_coef"):
        hp[key] = checks.real(named(key), hp[key], 0.0, 1e6)
    hp["max_grad_norm"] = checks.real(named("max_grad_norm"), hp["max_grad_norm"], 0.0, 1e9,
                                      lo_open=True)
    if hp["log_std_init"] is not None:
        hp["log_std_init"] = checks.real(named("log_std_init"), hp["log_std_init"], -20.0, 5.0)
    arch = hp["net_arch"]
    if isinstance(arch, (str, bytes)) or not hasattr(arch, "__iter__") or not list(arch):
        raise TypeError(f"{named('net_arch')} must be a non-empty list of layer widths, got "
                        f"{arch!r}")
    hp["net_arch"] = tuple(checks.integer(f"{named('net_arch')}[{i}]",
                                          int(w) if isinstance(w, float) and w.is_integer()
                                          else w, 1, 100_000)
                           for i, w in enumerate(arch))


def _env_value(text: str):
    """An --env-kwargs value: a Python literal (number, bool, None, tuple) or a plain string."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def make_net(in_dim: int, out_dim: int, hidden: tuple[int, ...], out_std: float, zero=False):
    import torch
    from torch import nn

    layers, last = [], in_dim
    for h in hidden:
        layers += [nn.Linear(last, h), nn.Tanh()]
        last = h
    layers.append(nn.Linear(last, out_dim))
    for layer in layers:
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight, np.sqrt(2))
            nn.init.zeros_(layer.bias)
    nn.init.orthogonal_(layers[-1].weight, out_std)
    if zero:
        with torch.no_grad():
            layers[-1].weight.zero_()
    return nn.Sequential(*layers)


def make_agent(obs_dim: int, act_dim: int, hidden: tuple[int, ...], log_std_init: float,
               zero_mean: bool = False):
    """Actor-critic: separate tanh MLPs, Gaussian policy with a state-independent std."""
    import torch
    from torch import nn

    class Agent(nn.Module):
        def __init__(self):
            super().__init__()
            self.actor = make_net(obs_dim, act_dim, hidden, 0.01, zero=zero_mean)
            self.critic = make_net(obs_dim, 1, hidden, 1.0)
            self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))

        def value(self, x):
            return self.critic(x).squeeze(-1)

        def act(self, x, action=None):
            mean = self.actor(x)
            dist = torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))
            if action is None:
                action = dist.sample()
            return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.value(x)

    return Agent()


def export_net(net) -> list:
    """A tanh MLP (:func:`make_net`) as ``[(W (in, out), b), ...]`` numpy float32
    (formation_env.saved's MLP)."""
    from torch import nn

    return [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
            for m in net if isinstance(m, nn.Linear)]


def export_layers(agent) -> list:
    """The actor as ``[(W (in, out), b), ...]`` numpy float32 (formation_env.saved's MLP)."""
    return export_net(agent.actor)


def load_actors(agents: dict, path: str, task, view: str, residual: bool) -> None:
    """Start each kind's actor from the networks of the saved MLP policy at ``path``
    (:mod:`formation_env.saved`); ``ValueError`` names the flag and what does not match."""
    import torch
    from torch import nn

    from formation_env.saved import load_policy

    try:
        saved = load_policy(path)
        saved.check_task(task)
        nets = saved.model
    except ValueError as exc:
        raise ValueError(f"--init-from: {exc}") from None
    if saved.backend != "mlp" or saved.view != view or residual:
        raise ValueError(f"--init-from {path}: needs a {view!r} MLP policy and a force-mode run; "
                         f"it is a {saved.backend} {saved.view!r} policy"
                         + (" and this run is residual" if residual else ""))
    for k, agent in agents.items():
        linear = [m for m in agent.actor if isinstance(m, nn.Linear)]
        layers = nets.get(k)
        if layers is None or [w.shape for w, _ in layers] != [tuple(m.weight.shape[::-1])
                                                               for m in linear]:
            raise ValueError(f"--init-from {path}: network {k!r} has layers "
                             f"{[w.shape for w, _ in layers or []]}, this run's actor "
                             f"{[tuple(m.weight.shape[::-1]) for m in linear]} (set --net-arch)")
        with torch.no_grad():
            for m, (w, b) in zip(linear, layers, strict=True):
                m.weight.copy_(torch.as_tensor(w.T))
                m.bias.copy_(torch.as_tensor(b))


class TeamView:
    """The vector env's observations, actions and rewards as groups of agents (B, n_g, ...):
    the kinds of the grouped view, or one group ``team`` of one 'agent' for the centralized."""

    def __init__(self, env):
        self.env = env
        self.centralized = env.view == "centralized"
        if self.centralized:
            self.groups = {"team": np.zeros(1, dtype=int)}
            self.obs_dim = {"team": env.single_observation_space.shape[0]}
            self.act_dim = {"team": env.single_action_space.shape[0]}
        else:
            self.groups = dict(env.groups)
            self.obs_dim = {k: env.single_observation_space[k].shape[1] for k in self.groups}
            self.act_dim = {k: env.single_action_space[k].shape[1] for k in self.groups}

    def obs(self, o) -> dict:
        return {"team": o[:, None, :]} if self.centralized else o

    def final_obs(self, info, rows) -> dict:
        fo = info["final_obs"]
        if self.centralized:
            return {"team": np.stack([fo[b] for b in rows])[:, None, :]}
        return {k: np.stack([fo[b][k] for b in rows]) for k in self.groups}

    def rewards(self, reward, info) -> dict:
        return {"team": reward[:, None]} if self.centralized else info["agent_rewards"]

    def actions(self, a: dict):
        return a["team"][:, 0, :] if self.centralized else a


class EpisodeLog:
    """Per-episode statistics of a SAME_STEP vector env, taken when an episode ends from the
    env's final infos (not from the next episode's reset): return (team-mean reward), length,
    final max distance error, reason code, success."""

    def __init__(self, num_envs: int):
        self.ret = np.zeros(num_envs)
        self.len = np.zeros(num_envs, dtype=int)
        self.done: list[tuple] = []

    def step(self, reward, terminated, truncated, info) -> None:
        self.ret += reward
        self.len += 1
        done = terminated | truncated
        for b in np.flatnonzero(done):
            fi = info["final_info"]
            err, reason = float(fi["max_error"][b]), int(fi["reason"][b])
            ok = err < SUCCESS_TOL and reason not in (1, 2)
            self.done.append((float(self.ret[b]), int(self.len[b]), err, reason, float(ok)))
            self.ret[b], self.len[b] = 0.0, 0

    def take(self) -> np.ndarray:
        out = np.array(self.done, dtype=float).reshape(-1, 5)
        self.done = []
        return out


class NetRunner:
    """The current actor networks as an evaluation runner (:mod:`formation_env.evaluation`)."""

    kind = "mlp"

    def __init__(self, label, view, options, networks):
        self.label, self.spec, self.options, self.note = label, label, options, ""
        self.view, self.networks = view, networks

    def reset(self, task, n):
        pass

    def check(self, task):
        pass

    def act(self, task, observations):
        from formation_env.saved import mlp_act

        return mlp_act(self.view, self.networks, task, observations)


def main(args: Args) -> dict:
    import torch

    from formation_env.envs.task import EnvConfig
    from formation_env.envs.vector import FormationVectorEnv
    from formation_env.evaluation import rollout
    from formation_env.registration import ENV_IDS
    from formation_env.task_registry import VERSIONS, get_task

    task, options = resolve_task(args.env, args.task, DEFAULT_TASK)
    if args.residual:
        options["action_mode"] = "residual"
    residual = EnvConfig.make(task, **options).action_mode == "residual"
    algo = algo_name(args.view, residual)
    spec = get_task(task)
    newest = next(iter(VERSIONS))  # a task name means the task's current defaults
    env_id = args.env or (f"formation_env/{spec.gym_name}{'Residual' if residual else ''}-"
                          f"{newest}" if spec.gym_name else None)
    hp, yaml_env_kwargs, hp_source = hyperparameters(args, env_id, algo_name(args.view, False))
    options.update(yaml_env_kwargs)
    options.update({k: _env_value(v) for k, v in args.env_kwargs.items()})
    try:
        cfg = EnvConfig.make(task, **options)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--env-kwargs: {exc}") from None
    if hp["log_std_init"] is None:  # fine-tuning starts close to the policy it loads
        hp["log_std_init"] = -2.0 if residual else -3.0 if args.init_from else -1.0
    if args.init_from is not None and args.warmup_updates is None and not hp["warmup_updates"]:
        hp["warmup_updates"] = 5  # the critic learns the loaded policy's values first
    seed_everything(args.seed, args.torch_threads)
    B, T = int(hp["num_envs"]), int(hp["num_steps"])
    env = FormationVectorEnv(B, task, view=args.view, autoreset_mode="SameStep", **options)
    view = TeamView(env)
    groups = view.groups
    out = run_dir(args.runs, task, algo, args.seed)
    agents, opts = {}, {}
    for k in groups:
        agents[k] = make_agent(view.obs_dim[k], view.act_dim[k], tuple(hp["net_arch"]),
                               hp["log_std_init"], zero_mean=residual)
        opts[k] = torch.optim.Adam(agents[k].parameters(), lr=hp["learning_rate"], eps=1e-5)
    if args.init_from is not None:
        load_actors(agents, args.init_from, env.task, args.view, residual)
    n_updates = max(1, hp["total_timesteps"] // (B * T))
    buf = {k: {"obs": torch.zeros(T, B, idx.size, view.obs_dim[k]),
               "act": torch.zeros(T, B, idx.size, view.act_dim[k]),
               "logp": torch.zeros(T, B, idx.size), "val": torch.zeros(T, B, idx.size),
               "rew": torch.zeros(T, B, idx.size)} for k, idx in groups.items()}
    dones = torch.zeros(T, B)
    obs, _ = env.reset(seed=args.seed * 100_003)
    obs = view.obs(obs)
    next_done = torch.zeros(B)
    log = EpisodeLog(B)
    progress = open(out / "progress.csv", "w", newline="")
    writer = csv.writer(progress)
    writer.writerow(["env_steps", "wall_s", "episodes", "ep_return", "ep_length", "final_max_err",
                     "success", "collisions", "non_finite"])
    curve_f = open(out / "curve.csv", "w", newline="")
    curve = csv.writer(curve_f)
    curve.writerow(["env_steps", "wall_s", "val_success", "val_final_max", "val_return"])
    label = args.label or {"ippo": "decentralized PPO", "ppo": "centralized PPO",
                           "rippo": "residual PPO", "rppo": "residual PPO (centralized)"}[algo]
    run_options = {k: v for k, v in options.items() if k != "max_steps"}
    val_seeds = list(range(VAL_SEED_START, VAL_SEED_START + args.val_seeds))
    t_final = cfg.max_steps * cfg.dt

    def validate(steps, wall):
        if not val_seeds:
            return None
        nets = {k: export_layers(a) for k, a in agents.items()}
        ep = rollout(NetRunner(label, args.view, run_options, nets), task, val_seeds, t_final)
        row = (steps, wall, float(ep.metrics["success"].mean()),
               float(ep.metrics["final_max"].mean()), float(ep.metrics["return"].mean()))
        curve.writerow([row[0], f"{row[1]:.2f}", f"{row[2]:.4f}", f"{row[3]:.5g}",
                        f"{row[4]:.3f}"])
        curve_f.flush()
        return row

    print(f"run directory: {out}\nhyperparameters ({hp_source or 'defaults'}): {hp}", flush=True)
    train_wall, steps, next_eval = 0.0, 0, 0
    t_start = time.perf_counter()
    validate(0, 0.0)
    t0 = time.perf_counter()
    mb = hp["batch_size"]
    bar = None
    if show_progress(args.progress):
        from tqdm.auto import tqdm

        bar = tqdm(total=n_updates * B * T, unit="step", mininterval=5.0, dynamic_ncols=True,
                   file=sys.stderr, desc=label)
    for update in range(n_updates):
        frac = 1.0 - update / n_updates if hp["lr_schedule"] == "linear" else 1.0
        for o in opts.values():
            o.param_groups[0]["lr"] = frac * hp["learning_rate"]
        for t in range(T):
            dones[t] = next_done
            actions = {}
            with torch.no_grad():
                for k in groups:
                    x = torch.as_tensor(obs[k])
                    a, logp, _, v = agents[k].act(x)
                    buf[k]["obs"][t], buf[k]["act"][t] = x, a
                    buf[k]["logp"][t], buf[k]["val"][t] = logp, v
                    actions[k] = np.clip(a.numpy(), -1.0, 1.0)
            raw_obs, reward, term, trunc, info = env.step(view.actions(actions))
            obs = view.obs(raw_obs)
            steps += B
            rewards = view.rewards(reward, info)
            boot = np.flatnonzero(trunc & ~term)  # bootstrap a time limit from the final obs
            final = view.final_obs(info, boot) if boot.size else None
            for k in groups:
                r = torch.as_tensor(rewards[k], dtype=torch.float32)
                if final is not None:
                    with torch.no_grad():
                        r[boot] += hp["gamma"] * agents[k].value(torch.as_tensor(final[k]))
                buf[k]["rew"][t] = r
            log.step(reward, term, trunc, info)
            next_done = torch.as_tensor(term | trunc, dtype=torch.float32)
        for k, idx in groups.items():  # GAE per agent, then one PPO update per network
            with torch.no_grad():
                next_val = agents[k].value(torch.as_tensor(obs[k]))
                adv = torch.zeros_like(buf[k]["rew"])
                last = torch.zeros(B, idx.size)
                for t in reversed(range(T)):
                    nonterm = 1.0 - (next_done if t == T - 1 else dones[t + 1])
                    nv = next_val if t == T - 1 else buf[k]["val"][t + 1]
                    delta = buf[k]["rew"][t] + hp["gamma"] * nv * nonterm[:, None] - \
                        buf[k]["val"][t]
                    last = delta + hp["gamma"] * hp["gae_lambda"] * nonterm[:, None] * last
                    adv[t] = last
                ret = adv + buf[k]["val"]
            flat = {name: x.reshape(T * B * idx.size, *x.shape[3:])
                    for name, x in (("obs", buf[k]["obs"]), ("act", buf[k]["act"]),
                                    ("logp", buf[k]["logp"]), ("adv", adv), ("ret", ret))}
            n = flat["logp"].shape[0]
            size = max(1, n // 8) if mb is None else max(1, min(int(mb), n))
            actor_frozen = update < hp["warmup_updates"]
            for _ in range(hp["n_epochs"]):
                perm = torch.randperm(n)
                for s in range(0, n, size):
                    j = perm[s:s + size]
                    _, logp, ent, v = agents[k].act(flat["obs"][j], flat["act"][j])
                    ratio = (logp - flat["logp"][j]).exp()
                    a = flat["adv"][j]
                    if a.numel() > 1:  # (the std of one sample is NaN)
                        a = (a - a.mean()) / (a.std() + 1e-8)
                    clip = hp["clip_range"]
                    pg = torch.max(-a * ratio, -a * ratio.clamp(1 - clip, 1 + clip)).mean()
                    vl = 0.5 * ((v - flat["ret"][j]) ** 2).mean()
                    loss = hp["vf_coef"] * vl
                    if not actor_frozen:
                        loss = loss + pg - hp["ent_coef"] * ent.mean()
                    opts[k].zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(agents[k].parameters(), hp["max_grad_norm"])
                    opts[k].step()
        train_wall += time.perf_counter() - t0
        if bar is not None:
            bar.update(B * T)
        r = log.take()
        if r.size:
            writer.writerow([steps, f"{train_wall:.1f}", len(r), f"{r[:, 0].mean():.3f}",
                             f"{r[:, 1].mean():.1f}", f"{r[:, 2].mean():.4g}",
                             f"{r[:, 4].mean():.3f}", int((r[:, 3] == 1).sum()),
                             int((r[:, 3] == 2).sum())])
            progress.flush()
            print(f"steps {steps:>9,}  {steps / train_wall:>7,.0f}/s  episodes {len(r):>4}  "
                  f"return {r[:, 0].mean():7.2f}  final max err {r[:, 2].mean():.4f} m  "
                  f"success {r[:, 4].mean():.0%}  collisions {int((r[:, 3] == 1).sum())}  "
                  f"diverged {int((r[:, 3] == 2).sum())}",
                  flush=True)
        stop = args.time_limit_min is not None and train_wall > 60 * args.time_limit_min
        if steps >= next_eval + args.eval_every or update == n_updates - 1 or stop:
            next_eval = steps
            row = validate(steps, train_wall)
            if row:
                print(f"  validation ({len(val_seeds)} seeds): success {row[2]:.0%}  "
                      f"final max err {row[3]:.4f} m  return {row[4]:.1f}", flush=True)
        t0 = time.perf_counter()
        if stop:
            break
    if bar is not None:
        bar.close()
    progress.close()
    curve_f.close()
    from formation_env.saved import save_mlp_policy

    total_wall = time.perf_counter() - t_start
    save_mlp_policy({k: export_layers(a) for k, a in agents.items()}, out, task=task,
                    options=options, algo=algo, view=args.view, total_timesteps=steps,
                    extra={"args": asdict(args), "hyperparameters": hp,
                           "hyperparameters_from": hp_source, "train_wall_s": train_wall,
                           "env_id": env_id})
    summary = {"task": task, "algo": algo, "label": label, "view": args.view,
               "residual": residual, "env_id": env_id, "options": options, "seed": args.seed,
               "hyperparameters": hp, "hyperparameters_from": hp_source, "env_steps": steps,
               "train_wall_s": train_wall, "total_wall_s": total_wall,
               "env_steps_per_s": steps / max(train_wall, 1e-9), "run_dir": str(out)}
    assert env_id is None or env_id in ENV_IDS
    if args.eval_seeds:
        from formation_env.evaluation import (
            plan_evaluation,
            run_plan,
            task_horizon,
            trained_integrator,
        )

        # the analytic rows integrate as the trained policy does, over the task's horizon
        plan = plan_evaluation([*args.compare, str(out)], task, n_seeds=args.eval_seeds,
                               options=trained_integrator([out]), t_final=task_horizon(task))
        plan.runners[-1].label = label
        res = run_plan(plan)
        res.command = ("python -m baselines.vec_ppo " + " ".join(sys.argv[1:])).strip()
        s = res.summaries[-1]
        summary["eval"] = {m: s[m] for m in ("success", "final_max", "settling", "return",
                                             "energy")}
        summary["eval"]["collisions"] = s["collisions"]
        summary["eval"]["diverged"] = s["diverged"]
        # beside the run by default: the comparison is part of the run's outputs
        heldout = Path(args.results_dir) if args.results_dir is not None else out / "heldout"
        res.write(heldout, plots=False)
        summary["eval"]["results_dir"] = str(heldout)
        print(res.markdown())
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    print(json.dumps({k: summary[k] for k in ("task", "algo", "env_steps", "train_wall_s",
                                               "env_steps_per_s", "run_dir")}, default=float))
    if "eval" in summary:
        print("held-out:", json.dumps(summary["eval"], default=float))
    return summary


if __name__ == "__main__":
    run_cli(main, Args, "python -m baselines.vec_ppo")
