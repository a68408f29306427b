"""TorchRL: wrap the ParallelEnv with ``PettingZooWrapper`` (agents grouped by kind) and roll out.

    python examples/torchrl_rollout.py --steps 50

``PettingZooWrapper`` groups agents by the prefix of their name, so the planar agents form the
group ``"planar"`` (observation (3, 14), action (3, 2)) and the free agent the group ``"free"``
((1, 15), (1, 3)); each group is one tensordict entry that a TorchRL/BenchMARL multi-agent
network processes with shared or per-agent parameters.

TorchRL turns every info entry into a tensor: the env's infos are all numeric and of a fixed
shape per agent (``info["reason"]`` is the integer code, ``formation_env.REASONS`` names it: 0
running, 1 collision, 2 non_finite, 3 time_limit), so the env is wrapped as it is.

:func:`benchmarl_task` is the same env as a BenchMARL ``TaskClass`` (BenchMARL 1.5 needs
``torchrl<0.12``, so it lives in its own environment; see docs/trainers.md).
"""

from __future__ import annotations

import argparse

GROUP_MAP_BY_KIND = "by_kind"


def group_by_kind(env) -> dict[str, list[str]]:
    """TorchRL's ``group_map``: ``{"planar": [planar_0, ...], "free": [free_0, ...]}``.

    The agents of one group must have the same spaces (TorchRL stacks them). On formations
    where agents of one kind have different numbers of neighbours (``square``, ``hexagon``,
    ``random_<N>``) a kind is split by observation size: ``planar_obs10``, ``planar_obs14``, ...
    (with ``obs_pad=True`` the agents of a kind have one shape: one group per kind again).
    """
    kinds: dict[str, list[str]] = {}
    for a in env.possible_agents:
        kinds.setdefault(a.rsplit("_", 1)[0], []).append(a)
    groups: dict[str, list[str]] = {}
    for kind, agents in kinds.items():
        dims = {a: env.observation_space(a).shape[0] for a in agents}
        for a in agents:
            name = kind if len(set(dims.values())) == 1 else f"{kind}_obs{dims[a]}"
            groups.setdefault(name, []).append(a)
    return groups


def make_torchrl_env(scenario: str = "tetrahedron", seed: int | None = 0, device="cpu",
                     **options):
    """The formation env as a TorchRL ``EnvBase`` (``PettingZooWrapper``, one group per kind,
    global state under ``"state"``); ``options`` go to :func:`formation_env.parallel_env`."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    import formation_env

    env = formation_env.parallel_env(scenario, **options)
    return PettingZooWrapper(env, group_map=group_by_kind(env),
                             return_state=True, seed=seed, device=device)


try:  # optional: BenchMARL (needs torchrl<0.12 in its 1.5 release)
    from benchmarl.environments.pettingzoo.common import PettingZooClass
except ImportError:
    PettingZooClass = None

if PettingZooClass is not None:

    class FormationBenchmarlClass(PettingZooClass):
        """BenchMARL ``TaskClass`` of the formation env: PettingZooClass's spec handling with this
        env's constructor; ``config`` = ``{"scenario": ..., "max_steps": ..., **env options}``."""

        def get_env_fun(self, num_envs, continuous_actions, seed, device):
            cfg = dict(self.config)
            scenario = cfg.pop("scenario")
            return lambda: make_torchrl_env(scenario, seed=seed, device=device, **cfg)

        def supports_continuous_actions(self) -> bool:
            return True

        def supports_discrete_actions(self) -> bool:
            return False

        def has_state(self) -> bool:
            return True

        def has_render(self, env) -> bool:
            return False

        def get_env_transforms(self, env) -> list:
            # the global state is float64 (env.state_space); the critics are float32
            from torchrl.envs import DoubleToFloat

            return [DoubleToFloat(in_keys=["state"])]

        def max_steps(self, env) -> int:
            return int(self.config["max_steps"])

        @staticmethod
        def env_name() -> str:
            return "formation"


def benchmarl_task(scenario: str = "tetrahedron", **options):
    """The env as a BenchMARL task (a ``TaskClass``, for ``benchmarl.experiment.Experiment``).

    ``options`` are :func:`formation_env.parallel_env` options (``max_steps`` defaults to 600);
    continuous actions only; the global state is ``env.state()``.
    """
    if PettingZooClass is None:
        raise ImportError("benchmarl_task needs BenchMARL: pip install benchmarl "
                          "(1.5 requires torchrl<0.12)")
    return FormationBenchmarlClass(name=scenario.upper(),
                                   config={"scenario": scenario, "max_steps": 600, **options})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="tetrahedron")
    ap.add_argument("--action-mode", default="residual", choices=["residual", "force"])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--max-steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    env = make_torchrl_env(args.scenario, seed=args.seed, action_mode=args.action_mode,
                           max_steps=args.max_steps)
    print("groups:", env.group_map)
    # random actions (replace by a policy module: env.rollout(n, policy))
    td = env.rollout(args.steps, break_when_any_done=False)
    for group in env.group_map:
        r = td["next", group, "reward"]
        print(f"{group}: observation {tuple(td[group, 'observation'].shape)}, "
              f"action {tuple(td[group, 'action'].shape)}, mean reward {r.mean().item():.4f}")
    env.close()
    return td


if __name__ == "__main__":
    main()
