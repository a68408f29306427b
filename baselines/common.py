"""Shared pieces of the training scripts: arguments, env construction, run directories, saving.

Every script builds its envs from a task of the registry (``--task tetrahedron``, or a
registered Gymnasium id ``--env formation_env/Tetrahedron-v0``: its task and options) plus the
flags that say otherwise (``None``: the task's value), and saves the model with
:func:`formation_env.saved.save_policy`, so that ``formation-env evaluate`` rebuilds exactly the
env it was trained on:

    runs/<task>__<algo>__<seed>__<time>/
        model.zip            the SB3 model
        model.json           formation_env.saved format: task, env options, interface, view, ...
        vecnormalize.npz     observation statistics, as arrays (when trained with --normalize)
        checkpoints/         periodic checkpoints (each a run directory of its own)
        events.out.tfevents* tensorboard logs

Arguments are a dataclass with a docstring per field, parsed with ``tyro.cli`` (CleanRL style).

Seeds: training episodes use seeds < :data:`EVAL_SEED_START`; the evaluation harness uses
``EVAL_SEED_START, EVAL_SEED_START + 1, ...`` (held out).
"""

from __future__ import annotations

import random
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from formation_env.core.controllers import CONTROLLERS
from formation_env.envs.task import REASONS
from formation_env.evaluation import EVAL_SEED_START
from formation_env.registration import ENV_IDS
from formation_env.saved import save_policy
from formation_env.task_registry import get_task

__all__ = [
    "EVAL_SEED_START",
    "ActorWarmup",
    "Checkpoints",
    "EnvId",
    "EpisodeStats",
    "OptFloat",
    "OptInt",
    "OptStr",
    "ProgressBar",
    "Reference",
    "TaskBool",
    "TaskFloat",
    "TaskInt",
    "TaskName",
    "WallClockLimit",
    "env_options",
    "error_reward",
    "make_gym_env",
    "make_shared_vec_env",
    "make_vec_env",
    "resolve_task",
    "run_cli",
    "run_dir",
    "save_run",
    "seed_everything",
    "trainer_env",
    "zero_init_ppo",
    "zero_init_sac",
]


# --- argument types (tyro) -------------------------------------------------------------------------

_TASKS = "(default: the task's)"
TaskBool = Annotated[tyro.conf.DisallowNone[bool | None], tyro.conf.arg(help_behavior_hint=_TASKS)]
"""``--flag/--no-flag``; unset (None): the task's value."""
TaskInt = Annotated[tyro.conf.DisallowNone[int | None], tyro.conf.arg(help_behavior_hint=_TASKS)]
"""An integer env option; unset (None): the task's value."""
TaskFloat = Annotated[tyro.conf.DisallowNone[float | None],
                      tyro.conf.arg(help_behavior_hint=_TASKS)]
"""A number env option; unset (None): the task's value."""
Reference = Annotated[
    tyro.conf.DisallowNone[Literal[tuple(c for c in CONTROLLERS if c != "zero")] | None],
    tyro.conf.arg(help_behavior_hint=_TASKS)]
"""A reference controller of :data:`formation_env.core.controllers.CONTROLLERS` (the paper's
laws and the sampled-data designs ``pid``, ``adaptive-zoh``); unset (None): the task's value."""
EnvId = Annotated[tyro.conf.DisallowNone[Literal[tuple(ENV_IDS)] | None],
                  tyro.conf.arg(metavar="ID", help_behavior_hint="(default: unset)")]
"""A registered Gymnasium id of :data:`formation_env.registration.ENV_IDS`."""
_SAID = tyro.conf.arg(help_behavior_hint=lambda _: "")  # the field's docstring says the default
TaskName = Annotated[tyro.conf.DisallowNone[str | None],
                     tyro.conf.arg(aliases=("--scenario",), metavar="NAME",
                                   help_behavior_hint=lambda _: "")]
"""A task name of :mod:`formation_env.task_registry` (``--scenario`` is an alias)."""
OptInt = Annotated[tyro.conf.DisallowNone[int | None], _SAID]
"""An integer whose unset value (None) the field's docstring explains."""
OptFloat = Annotated[tyro.conf.DisallowNone[float | None], _SAID]
"""A number whose unset value (None) the field's docstring explains."""
OptStr = Annotated[tyro.conf.DisallowNone[str | None], _SAID]
"""A string whose unset value (None) the field's docstring explains."""


# --- seeding ---------------------------------------------------------------------------------------


def run_cli(main, args_type, prog: str):
    """``main(tyro.cli(args_type))`` as a script's entry point, its usage line naming ``prog``
    (``python -m baselines.<script>``): a ``ValueError`` (bad input) becomes one line
    ``<prog>: error: ...`` on stderr and exit status 2, no traceback."""
    import sys

    try:
        return main(tyro.cli(args_type, prog=prog))
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def seed_everything(seed: int, torch_threads: int = 1) -> None:
    """Seed Python, NumPy's legacy global RNG (SB3 uses it for replay sampling) and torch.

    The envs themselves take their randomness only from the seeds passed to ``reset``.
    """
    import torch

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - SB3's replay buffer samples from the global RNG
    torch.manual_seed(seed)
    torch.set_num_threads(torch_threads)
    torch.backends.cudnn.deterministic = True


# --- envs ------------------------------------------------------------------------------------------


def env_options(task: str, **overrides) -> tuple[str, dict]:
    """(task name, env options): the ``overrides`` that are not None (None: the task's value).

    The env applies the task's own options first (:class:`formation_env.EnvConfig.make`);
    ``ValueError`` for an unknown task.
    """
    return get_task(task).name, {k: v for k, v in overrides.items() if v is not None}


def resolve_task(env_id: str | None, task: str | None, default: str) -> tuple[str, dict]:
    """(task name, the id's options) of ``--env`` / ``--task`` (neither: ``default``).

    ``--env formation_env/<Name>[Residual]-v0`` names a task and options (``action_mode`` for
    the residual ids) in :data:`formation_env.registration.ENV_IDS`; ``--task`` a task. Both
    given: they must agree. ``ValueError`` names the flag.
    """
    if env_id is None:
        try:
            return get_task(default if task is None else task).name, {}
        except ValueError as exc:
            raise ValueError(f"--task: {exc}") from None
    if env_id not in ENV_IDS:
        raise ValueError(f"--env: unknown id {env_id!r}; the registered ids are "
                         f"{', '.join(ENV_IDS)}")
    name, options = ENV_IDS[env_id]
    if task is not None and get_task(task).name != name:
        raise ValueError(f"--env {env_id} is task {name!r} but --task says {task!r}: give one")
    return name, dict(options)


def trainer_env(args, default_task: str) -> tuple[str, dict, bool]:
    """(task, env options, residual) of a trainer's arguments.

    The options are the ``--env`` id's, then every env flag that is set (``obs_u_ref``,
    ``obs_theta``, ``max_steps``, ``reference``, ``residual_scale``; unset: the task's value),
    then ``action_mode="residual"`` with ``--residual``. ``residual`` is whether the resulting
    env is in residual mode (``--residual`` or a ``...Residual-v0`` id).
    """
    from formation_env.envs.task import EnvConfig

    task, id_options = resolve_task(args.env, args.task, default_task)
    flags = dict(obs_u_ref=args.obs_u_ref, obs_theta=args.obs_theta, max_steps=args.max_steps,
                 reference=args.reference, residual_scale=args.residual_scale,
                 action_mode="residual" if args.residual else None)
    task, options = env_options(task, **{**id_options,
                                         **{k: v for k, v in flags.items() if v is not None}})
    residual = EnvConfig.make(task, **options).action_mode == "residual"
    return task, options, residual


LOG_REWARD_EPS = 0.005
"""Scale (m) of the ``log`` training reward: linear below it, logarithmic above."""


def error_reward(env, kind: str = "abs"):
    """Wrap ``env`` so that its reward is a function of the distance errors e_k (m).

    - ``"abs"``: ``-mean_k |e_k|``;
    - ``"log"``: ``-mean_k ln(1 + |e_k| / eps)`` with eps = :data:`LOG_REWARD_EPS`: halving an
      error is worth the same at 1 m as at 1 cm, which is what a 2% settling time and a small
      final error ask for.

    The env's own ``-mean_k e_k^2`` gives almost no signal once the errors are a few centimetres,
    exactly where the settling time is decided. The env's collision penalty is kept.
    """
    import gymnasium as gym

    if kind not in ("abs", "log"):
        raise ValueError(f"reward must be 'env', 'abs' or 'log', got {kind!r}")
    penalty = env.unwrapped.task.config.collision_penalty

    class ErrorReward(gym.Wrapper):
        def step(self, action):
            obs, _, term, trunc, info = self.env.step(action)
            e = np.abs(info["edge_errors"])
            r = -float(np.mean(e if kind == "abs" else np.log1p(e / LOG_REWARD_EPS)))
            return obs, r - (penalty if term else 0.0), term, trunc, info

    return ErrorReward(env)


def make_gym_env(task: str, options: dict, reward: str = "env", seed: int | None = None):
    """A monitored :class:`~formation_env.FormationGymEnv` (``reward``: "env", "abs", "log")."""
    from stable_baselines3.common.monitor import Monitor

    from formation_env import FormationGymEnv

    env = FormationGymEnv(task, **options)
    if reward != "env":
        env = error_reward(env, reward)
    env = Monitor(env)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def make_vec_env(task: str, options: dict, n_envs: int, seed: int, reward: str = "env"):
    """``n_envs`` centralized envs in a DummyVecEnv, env k seeded ``seed + k`` (train seeds)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    if seed + n_envs > EVAL_SEED_START:
        raise ValueError(f"training seeds must stay below {EVAL_SEED_START}, got seed={seed} "
                         f"with n_envs={n_envs}")
    venv = DummyVecEnv([lambda k=k: make_gym_env(task, options, reward, seed + k)
                        for k in range(n_envs)])
    venv.seed(seed)
    return venv


def make_shared_vec_env(task: str, options: dict, n_envs: int, seed: int):
    """Parameter sharing: every agent is one sub-env of an SB3 VecEnv (SuperSuit).

    Observations are zero-padded at the end to the longest agent observation and actions to the
    widest action (planar agents ignore the padded z entry), so that one policy serves all
    agents. Uses ``formation_env.wrappers.shared_policy_vec_env`` when it exists.
    """
    import formation_env

    def env_fn():
        return formation_env.parallel_env(task, **options)

    try:
        from formation_env.wrappers import shared_policy_vec_env
    except ImportError:
        shared_policy_vec_env = None
    if shared_policy_vec_env is not None:
        return shared_policy_vec_env(env_fn, n_envs, seed)

    import supersuit as ss
    from stable_baselines3.common.vec_env import VecMonitor

    penv = ss.pad_action_space_v0(ss.pad_observations_v0(env_fn()))
    venv = ss.pettingzoo_env_to_vec_env_v1(penv)
    venv = ss.concat_vec_envs_v1(venv, n_envs, num_cpus=0, base_class="stable_baselines3")
    venv = VecMonitor(venv)
    venv.seed(seed)
    return venv


# --- run directory, saving -------------------------------------------------------------------------


def run_dir(root: str | Path, env_name: str, algo: str, seed: int) -> Path:
    """``<root>/<env>__<algo>__<seed>__<unix time>`` (created)."""
    path = Path(root) / f"{env_name}__{algo}__{seed}__{int(time.time())}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def save_run(path: Path, model, args, *, algo: str, view: str, task: str, options: dict,
             vecnorm=None, wall_time: float | None = None, extra: dict | None = None) -> Path:
    """Save ``model`` to ``path`` with :func:`formation_env.saved.save_policy`; return the
    ``model.zip``. ``extra`` of ``model.json``: the arguments, the wall time and ``extra``."""
    info = {"args": asdict(args) if hasattr(args, "__dataclass_fields__") else dict(args),
            "wall_time_s": wall_time, **(extra or {})}
    return save_policy(model, path, task=task, options=options, algo=algo, view=view,
                       vecnormalize=vecnorm, extra=info)


# --- residual policies: start exactly at the reference controller ---------------------------------


def zero_init_sac(model, log_std: float = -2.0) -> None:
    """Make an SB3 SAC/TD3 actor output exactly 0 (the reference controller) at every state.

    SAC: the Gaussian mean layer ``actor.mu`` gets zero weights and bias, so the deterministic
    action ``tanh(mu) = 0``; the log-std layer gets zero weights and bias ``log_std`` (a small
    exploration noise, ``exp(-2)`` = 0.14 before the tanh). TD3: the last linear layer of the
    actor and of its target. Call before training.
    """
    import torch

    actors = [model.actor] + ([model.actor_target] if hasattr(model, "actor_target") else [])
    with torch.no_grad():
        for actor in actors:
            if hasattr(actor, "log_std") and isinstance(actor.log_std, torch.nn.Linear):  # SAC
                last = actor.mu[0] if isinstance(actor.mu, torch.nn.Sequential) else actor.mu
                actor.log_std.weight.zero_()
                actor.log_std.bias.fill_(log_std)
            else:  # TD3: mu = Sequential(..., Linear, Tanh)
                last = [m for m in actor.mu if isinstance(m, torch.nn.Linear)][-1]
            last.weight.zero_()
            last.bias.zero_()


def zero_init_ppo(model, log_std: float = -2.0) -> None:
    """Make an SB3 PPO policy's mean action exactly 0 (zero ``action_net``) with a small std."""
    import torch

    with torch.no_grad():
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.zero_()
        model.policy.log_std.fill_(log_std)


def _actor_params(model):
    """Parameters that move the action: SAC/TD3 actor, or PPO policy head + policy MLP + log-std."""
    if hasattr(model, "actor"):
        return list(model.actor.parameters())
    pol = model.policy
    return (list(pol.mlp_extractor.policy_net.parameters())
            + list(pol.action_net.parameters()) + [pol.log_std])


def ActorWarmup(warmup_steps: int, verbose: int = 0):
    """Callback: the actor is frozen (``requires_grad = False``) for the first ``warmup_steps``.

    During the warm-up the critic (SAC: the Q networks; PPO: the value function) learns the value
    of the initial policy (the zero residual plus its small exploration noise), and only then
    does the actor start to move (Silver et al. 2018, Residual Policy Learning). Freezing through
    ``requires_grad`` keeps the optimiser from ever touching the actor's parameters (Adam skips
    parameters without a gradient), so they stay *exactly* at their initial values.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class _ActorWarmup(BaseCallback):
        def _on_training_start(self) -> None:
            self.frozen = warmup_steps > 0
            for p in _actor_params(self.model):
                p.requires_grad_(not self.frozen)

        def _on_step(self) -> bool:
            if self.frozen and self.num_timesteps >= warmup_steps:
                for p in _actor_params(self.model):
                    p.requires_grad_(True)
                self.frozen = False
                self.logger.record("warmup/actor_released_at", self.num_timesteps)
                if self.verbose:
                    print(f"actor released at step {self.num_timesteps}")
            return True

    return _ActorWarmup(verbose)


def EpisodeStats():
    """Callback: log each finished episode's final max |e_k| and its termination reason."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _EpisodeStats(BaseCallback):
        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
                if done and "edge_errors" in info:
                    self.logger.record_mean("episode/final_max_err",
                                            float(np.max(np.abs(info["edge_errors"]))))
                    self.logger.record_mean("episode/collided",
                                            float(info.get("reason") == REASONS.index("collision")))
            return True

    return _EpisodeStats()


def show_progress(wanted: bool) -> bool:
    """Whether to draw a progress bar: ``wanted`` (``--progress``, the default, or
    ``--no-progress``), stderr is a terminal, and tqdm is installed (it is in the ``train`` and
    ``plot`` extras; without it: no bar)."""
    if not wanted or not sys.stderr.isatty():
        return False
    try:
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True


def ProgressBar(total: int):
    """Callback: a tqdm bar over env steps (SB3's own bar needs ``rich``; this one only tqdm)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class _ProgressBar(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, unit="step", mininterval=5.0, dynamic_ncols=True,
                            file=sys.stderr)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return _ProgressBar()


def WallClockLimit(minutes: float | None):
    """Callback: stop training after ``minutes`` of wall-clock time (None: no limit)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _WallClockLimit(BaseCallback):
        def _on_training_start(self) -> None:
            self.t0 = time.perf_counter()

        def _on_step(self) -> bool:
            if minutes is None or time.perf_counter() - self.t0 < 60.0 * minutes:
                return True
            print(f"wall-clock limit of {minutes} min reached at step {self.num_timesteps}",
                  flush=True)
            return False

    return _WallClockLimit()


def Checkpoints(every: int, save, root: Path):
    """Callback: every ``every`` env steps call ``save(root / "<steps>")``.

    ``save`` is the script's own :func:`save_run` closure, so that each checkpoint directory holds
    a ``model.zip`` with its ``model.json`` (and ``vecnormalize.npz``) and evaluates directly.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class _Checkpoints(BaseCallback):
        def _on_training_start(self) -> None:
            self.next = every

        def _on_step(self) -> bool:
            if every > 0 and self.num_timesteps >= self.next:
                save(Path(root) / f"{self.num_timesteps:08d}")
                self.next += every
            return True

    return _Checkpoints()
