"""SAC (or TD3) on the centralized formation env, optionally as a residual on the adaptive controller.

Plain SAC learns the whole force (``action_mode="force"``). Residual SAC (``--residual``) learns a
correction added to the paper's adaptive IDA-PBC controller, which the env evaluates inside every
integrator stage (``action_mode="residual"``): u_i = u_ref,i + residual_scale * a_i. The actor's
mean layer starts at zero, so the untrained policy *is* the adaptive controller, and for the first
``warmup_steps`` only the critic learns (Silver et al. 2018, Residual Policy Learning).

    # residual SAC on the hard task (saturation, mass/damping uncertainty, sensor noise)
    python -m baselines.sac --residual --task hard_tetrahedron --total-timesteps 100000
    # the same from its registered Gymnasium id
    python -m baselines.sac --env formation_env/HardTetrahedronResidual-v0
    # plain SAC with parameter sharing (one policy for every agent, SuperSuit)
    python -m baselines.sac --shared --task tetrahedron
    # evaluate on 100 held-out seeds against the analytic controllers
    formation-env evaluate --scenario hard_tetrahedron --seeds 100 \
        --policies adaptive ida-pbc runs/<run> --trust-pickle  # model.zip unpickles

The env is the task's own (``--task`` or ``--env``: a registered id's task and options) unless a
flag says otherwise; ``python -m baselines.sac --help`` lists every flag. Outputs go to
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
    sys.exit("run it as a module, from the repository root: python -m baselines.sac")

from baselines.common import (
    ActorWarmup,
    Checkpoints,
    EnvId,
    EpisodeStats,
    OptFloat,
    OptInt,
    OptStr,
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
    zero_init_sac,
)

DEFAULT_TASK = "hard_tetrahedron"


@dataclass
class Args:
    """SAC / TD3 / residual SAC on the formation env."""

    env: EnvId = None
    """a registered Gymnasium id (formation_env/<Name>-v0, formation_env/<Name>Residual-v0): its task and options"""
    task: TaskName = None
    """task name (`formation-env tasks` lists them); default hard_tetrahedron, or the task of --env"""
    algo: Literal["sac", "td3"] = "sac"
    """off-policy algorithm"""
    residual: bool = False
    """learn a residual on the reference controller (action_mode='residual'; implied by a ...Residual-v0 --env)"""
    reference: Reference = None
    """reference controller of the residual: adaptive, ida-pbc, gradient, pid or adaptive-zoh"""
    residual_scale: TaskFloat = None
    """residual force per unit action, N"""
    warmup_steps: int = 5_000
    """residual only: env steps during which the actor is frozen and only the critic learns"""
    init_log_std: float = -2.0
    """residual only: initial log-std of the actor (SAC) before the tanh"""
    shared: bool = False
    """parameter sharing: one policy for all agents (per-agent padded obs/actions); trains on the env's reward"""
    obs_u_ref: TaskBool = None
    """observe the reference controller's force (residual: the force being corrected)"""
    obs_theta: TaskBool = None
    """observe the adaptive controller's damping estimate"""
    max_steps: TaskInt = None
    """training episode length, control periods (truncation is bootstrapped: shorter episodes diversify the starts)"""
    reward: Literal["env", "abs", "log"] = "env"
    """training reward: 'env' = the task's -mean_k e_k^2, 'abs' = -mean_k |e_k|, 'log' = -mean_k ln(1 + |e_k| / 5 mm)"""
    total_timesteps: int = 100_000
    """env steps (transitions) to train for"""
    time_limit_min: OptFloat = None
    """stop (and save) after this many minutes of wall-clock time (default: no limit)"""
    n_envs: int = 1
    """parallel envs (DummyVecEnv, one process)"""
    seed: int = 0
    """seed of torch, the replay sampling and the training episodes (env k uses seed + k)"""
    learning_rate: float = 3e-4
    """Adam learning rate of actor, critic and entropy coefficient"""
    buffer_size: int = 300_000
    """replay buffer size, transitions"""
    batch_size: int = 128
    """minibatch size"""
    gamma: float = 0.99
    """discount factor (0.99 ~ a 5 s horizon at dt = 0.05 s)"""
    tau: float = 0.005
    """target network soft-update rate"""
    train_freq: int = 1
    """env steps (per env) between updates"""
    gradient_steps: int = 1
    """gradient steps per update"""
    learning_starts: OptInt = None
    """steps of uniform random actions before learning (default: 0 with --residual, else 5000)"""
    ent_coef: OptStr = None
    """SAC entropy coefficient: 'auto', 'auto_<init>' or a number (default: 'auto_0.001' with --residual)"""
    net_arch: list[int] = field(default_factory=lambda: [128, 128])
    """hidden layers of actor and critics"""
    normalize: bool = True
    """normalise observations with running statistics (VecNormalize, saved with the model)"""
    checkpoint_every: int = 25_000
    """env steps between checkpoints"""
    runs: str = "runs"
    """root directory of the run directories"""
    progress: bool = True
    """a tqdm bar over env steps on stderr when it is a terminal (--no-progress: none)"""
    torch_threads: int = 1
    """torch intra-op threads"""


def main(argv: list[str] | None = None) -> Path:
    args = tyro.cli(Args, args=argv, prog="python -m baselines.sac")
    task, options, args.residual = trainer_env(args, DEFAULT_TASK)
    if args.shared and args.reward != "env":
        raise ValueError(f"--reward {args.reward}: parameter sharing (--shared) trains on the "
                         "env's own reward; drop --reward")
    algo = ("r" if args.residual else "") + args.algo + ("_shared" if args.shared else "")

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
    import numpy as np
    from stable_baselines3 import SAC, TD3
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.noise import NormalActionNoise

    learning_starts = args.learning_starts
    if learning_starts is None:  # residual: the first data comes from the reference controller
        learning_starts = 0 if args.residual else 5000
    common = dict(learning_rate=args.learning_rate, buffer_size=args.buffer_size,
                  batch_size=args.batch_size, gamma=args.gamma, tau=args.tau,
                  train_freq=args.train_freq, gradient_steps=args.gradient_steps,
                  learning_starts=learning_starts, seed=args.seed, verbose=0)
    if args.algo == "sac":
        kw = {"log_std_init": args.init_log_std} if args.residual else {}
        # residual: a small initial entropy coefficient, so that the entropy bonus does not
        # swamp rewards of ~0.05 per step when the actor is released
        ent_coef = args.ent_coef or ("auto_0.001" if args.residual else "auto")
        ent_coef = ent_coef if ent_coef.startswith("auto") else float(ent_coef)
        model = SAC("MlpPolicy", venv, policy_kwargs=dict(net_arch=args.net_arch, **kw),
                    ent_coef=ent_coef, **common)
    else:
        n_act = venv.action_space.shape[0]
        noise = NormalActionNoise(np.zeros(n_act), 0.1 * np.ones(n_act))
        model = TD3("MlpPolicy", venv, policy_kwargs=dict(net_arch=args.net_arch),
                    action_noise=noise, **common)
    if args.residual:
        zero_init_sac(model, log_std=args.init_log_std)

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
    model.learn(args.total_timesteps, callback=CallbackList(callbacks), log_interval=4)
    wall = time.perf_counter() - t0

    # --- save ----------------------------------------------------------------------------------
    out = save(path)
    print(f"trained {model.num_timesteps} steps in {wall:.0f} s "
          f"({model.num_timesteps / wall:.0f} steps/s); saved {out}", flush=True)
    venv.close()
    return out


if __name__ == "__main__":
    main()
