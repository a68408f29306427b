"""The centralized single-agent view through the Gymnasium registry.

    python examples/gymnasium_make.py --id formation_env/PaperTetrahedronResidual-v0

Two spellings of every id work:

- ``gymnasium.make("formation_env:formation_env/PaperTetrahedron-v0")`` imports ``formation_env`` itself
  (the part before the colon is a module to import), so it works in a fresh interpreter;
- ``gymnasium.make("formation_env/PaperTetrahedron-v0")`` (namespaced) once ``formation_env``
  has been imported.

Options of :class:`~formation_env.envs.parallel.FormationParallelEnv` are keyword arguments of
``make``. The registry's ``TimeLimit`` ends episodes after 600 steps; the env itself truncates at
its ``max_steps`` (600 as well), so pass both ``max_steps=`` and ``max_episode_steps=`` to change
the episode length. The observation is the concatenation of every agent's observation, the action
the concatenation of every agent's action (``env.unwrapped.obs_slices`` / ``action_slices``).
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--id", default="formation_env:formation_env/PaperTetrahedronResidual-v0")
    ap.add_argument("--max-steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    env = gymnasium.make(args.id, max_steps=args.max_steps, max_episode_steps=args.max_steps)
    print(env.spec.id, "->", env)
    print("observation space", env.observation_space, "action space", env.action_space)
    base = env.unwrapped
    print("agents", base.agent_names, "action slices", [(s.start, s.stop) for s in base.action_slices])

    from formation_env import reason_name  # imported by gymnasium.make above

    out = {}
    # In residual mode a zero action is the embedded adaptive controller; random actions perturb it.
    for label, policy in [("zero action", lambda: np.zeros(env.action_space.shape, np.float32)),
                          ("random action", env.action_space.sample)]:
        obs, info = env.reset(seed=args.seed)
        ret, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy())
            ret += reward
            steps += 1
            done = terminated or truncated
        err = float(np.abs(info["edge_errors"]).max())
        reason = reason_name(info["reason"])  # the integer code's name
        print(f"{label:>13}: {steps} steps, return {ret:8.3f}, ended by {reason}, "
              f"max |edge error| {err:.2e} m, V = {info['V']:.3e}")
        out[label] = {"return": ret, "steps": steps, "max_err": err, "reason": reason}
    env.close()
    return out


if __name__ == "__main__":
    main()
