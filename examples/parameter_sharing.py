"""One PPO policy shared by every agent (SuperSuit-style parameter sharing), seeded.

    python examples/parameter_sharing.py --total-timesteps 8192 --seed 0 --save
    formation-env evaluate --scenario tetrahedron --trust-pickle \
        --policies adaptive runs/tetrahedron__ppo_shared__0__<time>

Each agent of each game is one entry of a Stable-Baselines3 ``VecEnv``: observations are
zero-padded to the largest agent's (the planar agents' 14 entries become 15) and each agent uses
the first n_i entries of a 3-dimensional action. SuperSuit's own
``concat_vec_envs_v1(..., base_class="stable_baselines3")`` cannot be seeded under Gymnasium 1.x
(``PPO(seed=...)`` raises ``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``), so this
uses :func:`formation_env.wrappers.shared_policy_vec_env`, whose ``seed()`` works: two runs with
the same ``--seed`` are identical.

The task is learned in ``"residual"`` mode (the policy corrects the embedded adaptive controller),
which already starts from a good team. The default budget is a smoke run of a few seconds; real
training needs of the order of 1e6 steps. Note that with padding the entries of the observation
do not mean the same thing for a planar and a free agent (the free agent has 3 velocity entries);
the shared policy has to tell them apart from the zero padding.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from typing import Annotated, Literal

import numpy as np
import tyro

import formation_env
from formation_env.wrappers import PaddedParallelEnv, shared_policy_vec_env


@dataclass
class Args:
    """One PPO policy shared by every agent (parameter sharing), seeded."""

    task: Annotated[str, tyro.conf.arg(aliases=("--scenario",))] = "tetrahedron"
    """task of formation_env.task_registry (tetrahedron: random initial shapes, masses, damping)"""
    action_mode: Literal["residual", "force"] = "residual"
    """'residual' (correct the embedded controller) or 'force' (learn the whole force)"""
    max_steps: int = 200
    """control periods (0.05 s) per training episode"""
    num_vec_envs: int = 4
    """games played in parallel (each contributes one VecEnv entry per agent)"""
    total_timesteps: int = 8192
    """agent-steps to train for (summed over agents and games)"""
    n_steps: int = 128
    """PPO rollout length per VecEnv entry"""
    batch_size: int = 256
    """PPO minibatch size"""
    n_epochs: int = 5
    """PPO epochs per rollout"""
    seed: int = 0
    """seeds torch, the action sampling and the games' first resets (game k gets seed + k)"""
    torch_threads: int = 1
    """torch intra-op threads; a 64x64 MLP is fastest on one (more threads can be 10x slower)"""
    save: bool = False
    """save the model (formation_env.saved format) to <runs>/<task>__ppo_shared__<seed>__<time>/"""
    runs: str = "runs"
    """root directory of the run directories (with --save)"""


def parse_args(argv=None) -> Args:
    return tyro.cli(Args, args=argv)


def evaluate(model, args: Args, seed: int, episodes: int = 2) -> tuple[float, float]:
    """Mean team return of the shared policy and of the zero action (the embedded controller)."""
    out = []
    for use_model in (True, False):
        env = PaddedParallelEnv(formation_env.parallel_env(
            args.task, action_mode=args.action_mode, max_steps=args.max_steps))
        total = 0.0
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            while env.agents:
                if use_model:
                    acts = {a: model.predict(obs[a], deterministic=True)[0] for a in env.agents}
                else:
                    acts = {a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents}
                obs, rew, _, _, _ = env.step(acts)
                total += rew[env.possible_agents[0]]
        out.append(total / episodes)
    return out[0], out[1]


def main(argv=None) -> dict:
    args = parse_args(argv)
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(args.torch_threads)
    options = dict(action_mode=args.action_mode, max_steps=args.max_steps)

    def env_fn():
        return formation_env.parallel_env(args.task, **options)

    venv = shared_policy_vec_env(env_fn, args.num_vec_envs, seed=args.seed)
    model = PPO("MlpPolicy", venv, n_steps=args.n_steps, batch_size=args.batch_size,
                n_epochs=args.n_epochs, seed=args.seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.total_timesteps)
    elapsed = time.perf_counter() - t0
    print(f"trained {model.num_timesteps} agent-steps on {venv.num_envs} entries "
          f"({args.num_vec_envs} games x {venv.agents_per_game} agents) in {elapsed:.1f} s")
    ret_model, ret_zero = evaluate(model, args, seed=10_000 + args.seed)
    print(f"mean team return: shared PPO policy {ret_model:.3f}, zero residual {ret_zero:.3f}")
    out = {"timesteps": model.num_timesteps, "return_model": ret_model, "return_zero": ret_zero}
    if args.save:
        from formation_env.saved import save_policy

        run = os.path.join(args.runs, f"{args.task}__ppo_shared__{args.seed}__{int(time.time())}")
        out["model"] = save_policy(model, run, task=args.task, options=options, algo="ppo_shared",
                                   view="shared", extra={"args": asdict(args)})
        print(f"saved {out['model']} (formation-env evaluate --scenario {args.task} "
              f"--policies {run} --trust-pickle)")
    venv.close()
    return out


if __name__ == "__main__":
    main()
