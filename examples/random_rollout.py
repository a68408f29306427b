"""Random actions in the PettingZoo ParallelEnv: the smallest complete interaction loop.

    python examples/random_rollout.py --scenario tetrahedron --episodes 3 --seed 0

Only the first ``reset`` is seeded: it seeds the env's generator and every action space, and the
later episodes follow from them, so the whole run is reproducible from ``--seed``. In
``"residual"`` mode (the default here) a random action is a bounded disturbance added to the
embedded adaptive controller, so the formation is still reached; in ``"force"`` mode random
forces of up to ``u_max`` = 100 N usually end in a collision.
"""

from __future__ import annotations

import argparse

import numpy as np

import formation_env


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="tetrahedron", help="preset or 'tetrahedron'")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=600, help="control periods per episode")
    ap.add_argument("--action-mode", default="residual", choices=["force", "residual"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    env = formation_env.parallel_env(args.scenario, action_mode=args.action_mode,
                                     max_steps=args.max_steps)
    results = []
    for ep in range(args.episodes):
        obs, infos = env.reset(seed=args.seed if ep == 0 else None)
        ret, steps = 0.0, 0
        while env.agents:  # empty once the episode has ended (all agents end together)
            actions = {agent: env.action_space(agent).sample() for agent in env.agents}
            obs, rewards, terms, truncs, infos = env.step(actions)
            ret += rewards[env.possible_agents[0]]  # the team reward (local_ratio = 0)
            steps += 1
        reason = formation_env.reason_name(infos[env.possible_agents[0]]["reason"])
        max_err = max(float(np.abs(infos[a]["edge_errors"]).max()) for a in env.possible_agents)
        print(f"episode {ep}: {steps:4d} steps, return {ret:9.2f}, ended by {reason:>10}, "
              f"max |edge error| {max_err:.3f} m")
        results.append({"steps": steps, "return": ret, "reason": reason, "max_err": max_err})
    env.close()
    return results


if __name__ == "__main__":
    main()
