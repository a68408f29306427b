"""Shared pieces of the training scripts: env construction, run directories, saving, residual init.

Every script builds its envs from one dict of env options (the keyword arguments of
:class:`formation_env.FormationGymEnv`), saves that dict next to the model as JSON, and so lets
``formation-env evaluate`` rebuild exactly the env a model was trained on:

    runs/<env>__<algo>__<seed>__<time>/
        model.zip            the SB3 model
        model.json           {"algo", "interface", "scenario", "env_options", "normalize", ...}
        vecnormalize.pkl     observation statistics (when trained with --normalize)
        checkpoints/         periodic checkpoints
        events.out.tfevents* tensorboard logs

Seeds: training episodes use seeds < :data:`EVAL_SEED_START`; the evaluation harness uses
``EVAL_SEED_START, EVAL_SEED_START + 1, ...`` (held out).
"""

from __future__ import annotations

import json
import random
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from formation_env.evaluation import EVAL_SEED_START, scenario_options

__all__ = [
    "EVAL_SEED_START",
    "ActorWarmup",
    "Checkpoints",
    "EpisodeStats",
    "ProgressBar",
    "WallClockLimit",
    "env_options",
    "error_reward",
    "make_gym_env",
    "make_shared_vec_env",
    "make_vec_env",
    "parse_args",
    "run_dir",
    "save_run",
    "seed_everything",
    "zero_init_ppo",
    "zero_init_sac",
]


# --- seeding ---------------------------------------------------------------------------------------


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


def env_options(scenario: str, **overrides) -> tuple[str, dict]:
    """(env scenario, options) of a named evaluation scenario plus ``overrides``."""
    base, opts = scenario_options(scenario)
    return base, {**opts, **overrides}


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


def make_gym_env(scenario: str, options: dict, reward: str = "env", seed: int | None = None):
    """A monitored :class:`~formation_env.FormationGymEnv` (``reward``: "env", "abs", "log")."""
    from stable_baselines3.common.monitor import Monitor

    from formation_env import FormationGymEnv

    env = FormationGymEnv(scenario, **options)
    if reward != "env":
        env = error_reward(env, reward)
    env = Monitor(env)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def make_vec_env(scenario: str, options: dict, n_envs: int, seed: int, reward: str = "env"):
    """``n_envs`` centralized envs in a DummyVecEnv, env k seeded ``seed + k`` (train seeds)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    if seed + n_envs > EVAL_SEED_START:
        raise ValueError(f"training seeds must stay below {EVAL_SEED_START}, got seed={seed} "
                         f"with n_envs={n_envs}")
    venv = DummyVecEnv([lambda k=k: make_gym_env(scenario, options, reward, seed + k)
                        for k in range(n_envs)])
    venv.seed(seed)
    return venv


def make_shared_vec_env(scenario: str, options: dict, n_envs: int, seed: int):
    """Parameter sharing: every agent is one sub-env of an SB3 VecEnv (SuperSuit).

    Observations are zero-padded at the end to the longest agent observation and actions to the
    widest action (planar agents ignore the padded z entry), so that one policy serves all
    agents. Uses ``formation_env.wrappers.shared_policy_vec_env`` when it exists.
    """
    import formation_env

    def env_fn():
        return formation_env.parallel_env(scenario, **options)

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


def save_run(path: Path, model, args, *, algo: str, interface: str, scenario: str,
             env_scenario: str, options: dict, vecnorm=None, wall_time: float | None = None,
             name: str = "model") -> Path:
    """Save ``model`` as ``<name>.zip`` with ``<name>.json`` (env options) next to it."""
    path.mkdir(parents=True, exist_ok=True)
    model.save(path / f"{name}.zip")
    meta = {
        "algo": algo,
        "sb3_class": type(model).__name__,
        "interface": interface,  # "centralized" (FormationGymEnv) or "shared" (per agent)
        "scenario": scenario,  # name of the evaluation scenario trained on
        "env_scenario": env_scenario,  # the env's scenario argument
        "env_options": options,
        "normalize": vecnorm is not None,
        "total_timesteps": int(model.num_timesteps),
        "wall_time_s": wall_time,
        "args": asdict(args) if hasattr(args, "__dataclass_fields__") else dict(args),
    }
    if vecnorm is not None:
        vecnorm.save(str(path / "vecnormalize.pkl"))
    with open(path / f"{name}.json", "w") as fh:
        json.dump(meta, fh, indent=2, default=_json_default)
    return path / f"{name}.zip"


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, (tuple, Path)):
        return list(x) if isinstance(x, tuple) else str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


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
                                            float(info.get("reason") == "collision"))
            return True

    return _EpisodeStats()


# --- command line from a dataclass -----------------------------------------------------------------


def field_docs(cls) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal under each field)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def parse_args(cls, argv: list[str] | None = None):
    """Build ``cls`` (a dataclass of arguments) from the command line, ``--field-name value``.

    Booleans become ``--flag/--no-flag``; ``float | None`` accepts ``none``; the help of each
    option is the field's docstring.
    """
    import argparse
    import dataclasses
    import typing

    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip().split("\n")[0])
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        helptext = f"{docs.get(f.name, '')} (default: {default})"
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                                help=helptext)
            continue
        optional = type(None) in typing.get_args(tp)  # X | None
        base = next(a for a in typing.get_args(tp) if a is not type(None)) if optional else tp
        if typing.get_origin(base) in (list, tuple):
            inner = typing.get_args(base)[0]
            parser.add_argument(flag, type=inner, nargs="+", default=default, help=helptext)
            continue
        conv = base if base in (int, float, str) else str

        def typed(text, conv=conv, optional=optional):
            if optional and text.lower() == "none":
                return None
            return conv(text)

        parser.add_argument(flag, type=typed, default=default, help=helptext)
    ns = parser.parse_args(argv)
    return cls(**vars(ns))


def ProgressBar(total: int):
    """Callback: a tqdm bar over env steps (SB3's own bar needs ``rich``; this one only tqdm)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class _ProgressBar(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, unit="step", mininterval=5.0, dynamic_ncols=True)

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
    a ``model.zip`` with its ``model.json`` (and ``vecnormalize.pkl``) and evaluates directly.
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
