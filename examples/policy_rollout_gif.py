"""Render the paper's adaptive controller reaching the tetrahedron, as a GIF.

    python examples/policy_rollout_gif.py                     # -> results/rollout.gif
    python examples/policy_rollout_gif.py out.gif --reference ida-pbc --every 5

The env runs in ``"residual"`` mode with a zero residual (:class:`~formation_env.policies.ZeroPolicy`),
so every agent applies exactly the embedded reference controller, evaluated inside every RK4
stage (continuous-time control). Frames come from ``render_mode="rgb_array"`` (matplotlib):
the plane z = 0, the planar agents (blue), the free agent (orange) and the edges coloured by
their distance error (red: too long, blue: too short, grey: right). Needs the ``plot`` extra.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

import formation_env
from formation_env.policies import ZeroPolicy


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("output", nargs="?", default=os.path.join("results", "rollout.gif"))
    ap.add_argument("--scenario", default="paper_tetrahedron")
    ap.add_argument("--reference", default="adaptive", choices=["adaptive", "ida-pbc", "gradient"])
    ap.add_argument("--steps", type=int, default=600, help="control periods of 0.05 s")
    ap.add_argument("--every", type=int, default=10, help="render one frame every N steps")
    ap.add_argument("--fps", type=float, default=10.0, help="GIF playback frames per second")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import imageio.v3 as iio

    env = formation_env.parallel_env(args.scenario, action_mode="residual",
                                     reference=args.reference, render_mode="rgb_array",
                                     max_steps=args.steps)
    policy = ZeroPolicy(env)
    obs, infos = env.reset(seed=args.seed)
    policy.reset()
    frames = [env.render()]
    step = 0
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step(policy.act(obs))
        step += 1
        if step % args.every == 0 or not env.agents:
            frames.append(env.render())
    env.close()
    max_err = max(float(np.abs(infos[a]["edge_errors"]).max()) for a in env.possible_agents)

    out_dir = os.path.dirname(args.output)
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
    iio.imwrite(args.output, np.stack(frames), duration=1000.0 / args.fps, loop=0)
    print(f"{len(frames)} frames of {frames[0].shape[1]}x{frames[0].shape[0]} -> {args.output}; "
          f"after {step * env.config.dt:.1f} s max |edge error| = {max_err:.2e} m "
          f"({formation_env.reason_name(infos[env.possible_agents[0]]['reason'])})")
    return {"output": args.output, "frames": len(frames), "steps": step, "max_err": max_err}


if __name__ == "__main__":
    main()
