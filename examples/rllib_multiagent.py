"""Multi-agent PPO with Ray RLlib: one policy for the planar agents, one for the free agent.

    python examples/rllib_multiagent.py --iterations 1                 # local, tiny smoke run
    python examples/rllib_multiagent.py --iterations 50 --num-env-runners 2 --train-batch-size 4000

On a Ray cluster (start the head with ``ray start --head --port=6379`` and each worker with
``ray start --address=<head-ip>:6379``; this package must be installed on every node), run the
same script on any node with ``--address auto`` (or ``--address <head-ip>:6379``) and raise
``--num-env-runners`` to the number of CPUs you want to sample with.

The ParallelEnv is wrapped by RLlib's ``ParallelPettingZooEnv`` and registered with
``ray.tune.registry.register_env``. The planar agents (observation Box(14,), action Box(2,)) and
the free agent (Box(15,), Box(3,)) have different spaces, so they cannot share one network:
``policy_mapping_fn`` maps ``planar_*`` to the module ``"planar"`` and ``free_*`` to ``"free"``
(RLlib infers each module's spaces from the first agent mapped to it); the planar agents share
parameters among themselves. On formations whose agents of one kind have different numbers of
neighbours (``square``, ``hexagon``, ``random_<N>``) :func:`module_map` splits a kind by
observation size. Uses RLlib's new API stack (RLModule/Learner/EnvRunner), torch.

Install with ``pip install -e '.[rllib]'``: ``ray[rllib]`` itself pins an older ``gymnasium``
(Ray 2.61: ``gymnasium==1.2.2``) and would downgrade it; the extra lists RLlib's other
requirements instead (see docs/trainers.md).
"""

from __future__ import annotations

import argparse

ENV_NAME = "formation_v0"


def policy_mapping_fn(agent_id, episode=None, **kwargs):
    """``planar_k`` -> ``"planar"``, ``free_k`` -> ``"free"`` (agents of one kind share spaces on
    ``tetrahedron``/``paper_tetrahedron``; see :func:`module_map` for the other formations)."""
    return agent_id.rsplit("_", 1)[0]


def module_map(env) -> dict[str, str]:
    """``{agent: module id}``: one module per agent kind, split by observation size where agents
    of one kind have different numbers of neighbours (``square``, ``hexagon``, ``random_<N>``:
    ``planar_obs10``, ``planar_obs14``, ...), since one RLModule has one observation space."""
    kind = {a: policy_mapping_fn(a) for a in env.possible_agents}
    dims = {a: env.observation_space(a).shape[0] for a in env.possible_agents}
    out = {}
    for a in env.possible_agents:
        same = {dims[b] for b in env.possible_agents if kind[b] == kind[a]}
        out[a] = kind[a] if len(same) == 1 else f"{kind[a]}_obs{dims[a]}"
    return out


def env_creator(env_config: dict):
    """RLlib env factory: ``env_config`` holds :func:`formation_env.parallel_env` options
    (plus ``"scenario"``)."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    import formation_env

    cfg = dict(env_config)
    scenario = cfg.pop("scenario", "tetrahedron")
    return ParallelPettingZooEnv(formation_env.parallel_env(scenario, **cfg))


def make_config(scenario: str = "tetrahedron", action_mode: str = "residual",
                max_steps: int = 200, train_batch_size: int = 2000, minibatch_size: int = 200,
                num_epochs: int = 5, num_env_runners: int = 0, seed: int = 0, lr: float = 3e-4):
    """The PPO ``AlgorithmConfig`` (new API stack) for the formation env."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.tune.registry import register_env

    import formation_env

    register_env(ENV_NAME, env_creator)
    modules = module_map(formation_env.parallel_env(scenario, action_mode=action_mode))
    return (
        PPOConfig()
        .environment(ENV_NAME, env_config={"scenario": scenario, "action_mode": action_mode,
                                           "max_steps": max_steps})
        .framework("torch")
        .env_runners(num_env_runners=num_env_runners, num_envs_per_env_runner=1,
                     rollout_fragment_length="auto")
        .learners(num_learners=0)
        .multi_agent(policies=set(modules.values()),
                     policy_mapping_fn=lambda agent_id, episode=None, **kw: modules[agent_id])
        .training(train_batch_size_per_learner=train_batch_size, minibatch_size=minibatch_size,
                  num_epochs=num_epochs, lr=lr, gamma=0.99)
        .debugging(seed=seed)
    )


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="tetrahedron")
    ap.add_argument("--action-mode", default="residual", choices=["residual", "force"])
    ap.add_argument("--max-steps", type=int, default=200, help="control periods per episode")
    ap.add_argument("--iterations", type=int, default=1, help="PPO training iterations")
    ap.add_argument("--train-batch-size", type=int, default=2000,
                    help="env steps per iteration (each counts all agents)")
    ap.add_argument("--minibatch-size", type=int, default=200)
    ap.add_argument("--num-epochs", type=int, default=5)
    ap.add_argument("--num-env-runners", type=int, default=0,
                    help="remote sampling actors (0: sample in the driver process)")
    ap.add_argument("--num-cpus", type=int, default=2, help="CPUs of a local Ray instance")
    ap.add_argument("--address", default=None,
                    help="Ray cluster to join ('auto' or host:port); default: start a local one")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import ray

    if args.address:
        ray.init(address=args.address)
    else:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False, ignore_reinit_error=True)
    config = make_config(args.scenario, args.action_mode, args.max_steps, args.train_batch_size,
                         args.minibatch_size, args.num_epochs, args.num_env_runners, args.seed)
    algo = config.build_algo()
    result: dict = {}
    try:
        for it in range(args.iterations):
            result = algo.train()
            runners = result.get("env_runners", {})
            ret = runners.get("episode_return_mean", float("nan"))
            steps = runners.get("num_env_steps_sampled_lifetime", float("nan"))
            print(f"iter {it + 1}: env steps {steps}, mean episode return {ret}")
    finally:
        algo.stop()
    return result


if __name__ == "__main__":
    main()
