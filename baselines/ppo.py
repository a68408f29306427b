"""PPO on the centralized formation env or with parameter sharing; residual PPO on the adaptive controller.

Plain PPO learns the whole force (``action_mode="force"``). Residual PPO (``--residual``) learns a
correction added to the paper's adaptive IDA-PBC controller, evaluated inside every integrator
stage (``action_mode="residual"``): u_i = u_ref,i + residual_scale * a_i. The mean action head
starts at zero, so the untrained policy's deterministic action *is* the adaptive controller, and for
the first ``warmup_steps`` only the value function learns (Silver et al. 2018).

    # PPO with parameter sharing: one policy, every agent a sub-env (SuperSuit)
    python -m baselines.ppo --shared --task tetrahedron --total-timesteps 200000
    # residual PPO on the hard task, from its registered Gymnasium id
    python -m baselines.ppo --env formation_env/HardTetrahedronResidual-v0
    # evaluate on held-out seeds
    formation-env evaluate --scenario hard_tetrahedron --policies adaptive runs/<run> --trust-pickle

The env is the task's own (``--task`` or ``--env``: a registered id's task and options) unless a
flag says otherwise; ``python -m baselines.ppo --help`` lists every flag. Outputs go to
``runs/<task>__<algo>__<seed>__<time>/`` (tensorboard events, progress.csv, checkpoints/,
model.zip + model.json in the :mod:`formation_env.saved` format, vecnormalize.npz).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

if not __package__:  # run as a file: the imports below are the package's
    sys.exit("run it as a module, from the repository root: python -m baselines.ppo")

from baselines.common import (
    ActorWarmup,
    Checkpoints,
    EnvId,
    EpisodeStats,
    OptFloat,
    ProgressBar,
    Reference,
    TaskBool,
    TaskFloat,
    TaskInt,
    TaskName,
    WallClockLimit,
    make_shared_vec_env,
    make_vec_env,
    run_dir,
    save_run,
    seed_everything,
    show_progress,
    trainer_env,
    zero_init_ppo,
)

DEFAULT_TASK = "tetrahedron"


@dataclass
class Args:
    """PPO / residual PPO / parameter-sharing PPO on the formation env."""

    env: EnvId = None
    """a registered Gymnasium id (formation_env/<Name>-v0, formation_env/<Name>Residual-v0): its task and options"""
    task: TaskName = None
    """task name (`formation-env tasks` lists them); default tetrahedron, or the task of --env"""
    residual: bool = False
    """learn a residual on the reference controller (action_mode='residual'; implied by a ...Residual-v0 --env)"""
    reference: Reference = None
    """reference controller of the residual: adaptive, ida-pbc, gradient, pid or adaptive-zoh"""
    residual_scale: TaskFloat = None
    """residual force per unit action, N"""
    warmup_steps: int = 20_000
    """residual only: env steps during which the policy is frozen and only the value learns"""
    init_log_std: OptFloat = None
    """initial log-std of the Gaussian policy (default -2 with --residual, else 0)"""
    shared: bool = False
    """parameter sharing: one policy for all agents (per-agent padded obs/actions); trains on the env's reward"""
    obs_u_ref: TaskBool = None
    """observe the reference controller's force"""
    obs_theta: TaskBool = None
    """observe the adaptive controller's damping estimate"""
    max_steps: TaskInt = None
    """training episode length in control periods (evaluation uses the task's)"""
    reward: Literal["env", "abs", "log"] = "env"
    """training reward: 'env' = the task's -mean_k e_k^2, 'abs' = -mean_k |e_k|, 'log' = -mean_k ln(1 + |e_k| / 5 mm)"""
    total_timesteps: int = 200_000
    """env steps to train for (with --shared: agent steps, N per env step)"""
    time_limit_min: OptFloat = None
    """stop (and save) after this many minutes of wall-clock time (default: no limit)"""
    n_envs: int = 4
    """parallel envs (DummyVecEnv; with --shared: copies of the multi-agent env)"""
    seed: int = 0
    """seed of torch and of the training episodes (env k uses seed + k)"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    n_steps: int = 512
    """rollout length per env between updates"""
    batch_size: int = 256
    """minibatch size"""
    n_epochs: int = 10
    """epochs per update"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """PPO clipping"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    net_arch: list[int] = field(default_factory=lambda: [64, 64])
    """hidden layers of policy and value networks (separate)"""
    normalize: bool = True
    """normalise observations with running statistics (VecNormalize, saved with the model)"""
    checkpoint_every: int = 50_000
    """env steps between checkpoints"""
    runs: str = "runs"
    """root directory of the run directories"""
    progress: bool = True
    """a tqdm bar over env steps on stderr when it is a terminal (--no-progress: none)"""
    torch_threads: int = 1
    """torch intra-op threads"""


def main(argv: list[str] | None = None) -> Path:
    args = tyro.cli(Args, args=argv, prog="python -m baselines.ppo")
    task, options, args.residual = trainer_env(args, DEFAULT_TASK)
    if args.shared and args.reward != "env":
        raise ValueError(f"--reward {args.reward}: parameter sharing (--shared) trains on the "
                         "env's own reward; drop --reward")
    algo = ("r" if args.residual else "") + "ppo" + ("_shared" if args.shared else "")

    # --- seeding -------------------------------------------------------------------------------
    seed_everything(args.seed, args.torch_threads)

    # --- envs ----------------------------------------------------------------------------------
    if args.shared:
        venv = make_shared_vec_env(task, options, args.n_envs, args.seed)
    else:
        venv = make_vec_env(task, options, args.n_envs, args.seed, reward=args.reward)
    vecnorm = None
    if args.normalize:
        from stable_baselines3.common.vec_env import VecNormalize

        venv = vecnorm = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0)

    # --- model ---------------------------------------------------------------------------------
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.logger import configure

    log_std = args.init_log_std if args.init_log_std is not None else (
        -2.0 if args.residual else 0.0)
    model = PPO("MlpPolicy", venv, learning_rate=args.learning_rate, n_steps=args.n_steps,
                batch_size=args.batch_size, n_epochs=args.n_epochs, gamma=args.gamma,
                gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef,
                vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm, seed=args.seed,
                policy_kwargs=dict(net_arch=dict(pi=args.net_arch, vf=args.net_arch),
                                   log_std_init=log_std),
                verbose=0)
    if args.residual:
        zero_init_ppo(model, log_std=log_std)

    path = run_dir(args.runs, task, algo, args.seed)
    model.set_logger(configure(str(path), ["stdout", "csv", "tensorboard"]))
    t0 = time.perf_counter()

    def save(where: Path) -> Path:
        return save_run(where, model, args, algo=algo,
                        view="shared" if args.shared else "centralized", task=task,
                        options=options, vecnorm=vecnorm, wall_time=time.perf_counter() - t0,
                        extra={"env_id": args.env, "reward": args.reward})

    callbacks = [EpisodeStats(), WallClockLimit(args.time_limit_min),
                 Checkpoints(args.checkpoint_every, save, path / "checkpoints")]
    if args.residual and args.warmup_steps > 0:
        callbacks.append(ActorWarmup(args.warmup_steps, verbose=1))
    if show_progress(args.progress):
        callbacks.append(ProgressBar(args.total_timesteps))
    print(f"run directory: {path}", flush=True)

    # --- train ---------------------------------------------------------------------------------
    model.learn(args.total_timesteps, callback=CallbackList(callbacks), log_interval=1)
    wall = time.perf_counter() - t0

    # --- save ----------------------------------------------------------------------------------
    out = save(path)
    print(f"trained {model.num_timesteps} steps in {wall:.0f} s "
          f"({model.num_timesteps / wall:.0f} steps/s); saved {out}", flush=True)
    venv.close()
    return out


if __name__ == "__main__":
    main()
