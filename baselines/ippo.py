"""Decentralized PPO with parameter sharing per agent kind, on the native batched env.

The learned counterpart of the paper's distributed controller: every agent acts on its **own
observation** only (its velocity and its neighbours' relative positions, as the env gives them),
with one actor-critic network per agent kind (``planar``: 2 action dims, ``free``: 3) shared by
the agents of that kind (independent PPO with parameter sharing, "IPPO"). The critic also sees
only the agent's own observation, so the trained policy runs distributed. All formations step as
one batch in :class:`formation_env.envs.vector.FormationVectorEnv` (``view="grouped"``,
``autoreset_mode=SAME_STEP``); there is no per-env Python loop and no SuperSuit.

    python baselines/ippo.py --task tetrahedron --total-timesteps 2000000
    python baselines/ippo.py --env formation_env/Tetrahedron-v1 --num-envs 64

Episode statistics are logged when an episode ends, from the env's own final infos (return,
length, final max distance error, reason): ``runs/<task>__ippo__<seed>__<time>/progress.csv``.
At the end the policy is evaluated on held-out seeds through :mod:`formation_env.evaluation`
(``--eval-seeds``) and saved as ``policy.pt`` (both networks and the env options).
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from baselines.common import EnvId, TaskName, resolve_task, run_dir, seed_everything
from formation_env.evaluation import Runner

DEFAULT_TASK = "tetrahedron"


@dataclass
class Args:
    env: EnvId = None
    """a registered Gymnasium id (its task and options); default: --task"""
    task: TaskName = None
    """task name (formation-env tasks lists them); default: tetrahedron"""
    seed: int = 0
    """seed of the networks and of the training episodes (seed, seed + 1, ...)"""
    total_timesteps: int = 1_000_000
    """formation-steps to train for (one per formation and control period)"""
    num_envs: int = 32
    """formations stepped as one batch"""
    num_steps: int = 128
    """control periods per rollout and formation"""
    learning_rate: float = 3e-4
    """Adam step size (annealed linearly to 0)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 8
    """minibatches per epoch"""
    update_epochs: int = 5
    """epochs per rollout"""
    clip_coef: float = 0.2
    """PPO clip range"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    hidden: int = 128
    """width of the two hidden layers of every network"""
    log_std_init: float = -1.0
    """initial log standard deviation of the Gaussian policy"""
    torch_threads: int = 1
    """torch threads"""
    eval_seeds: int = 100
    """held-out seeds (10000 and up) of the final evaluation; 0 skips it"""
    compare: tuple[str, ...] = ("zero", "sampled:adaptive", "sampled:ida-pbc", "sampled:gradient",
                                "adaptive", "ida-pbc", "gradient")
    """policy specs evaluated on the same seeds beside the trained policy (formation-env
    evaluate's specs; the plain analytic names are privileged)"""
    results_dir: str | None = None
    """write the comparison (results.md, results.csv, episodes.csv) here"""
    time_limit_min: float | None = None
    """stop after this many minutes (the run is saved as it is)"""
    runs: str = "runs"
    """root directory of the run directories"""


def make_agent(obs_dim: int, act_dim: int, hidden: int, log_std_init: float):
    import torch
    from torch import nn

    def mlp(out: int, std: float):
        layers = [nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                  nn.Linear(hidden, out)]
        for layer in layers:
            if isinstance(layer, nn.Linear):
                nn.init.orthogonal_(layer.weight, np.sqrt(2))
                nn.init.zeros_(layer.bias)
        nn.init.orthogonal_(layers[-1].weight, std)
        return nn.Sequential(*layers)

    class Agent(nn.Module):
        def __init__(self):
            super().__init__()
            self.actor = mlp(act_dim, 0.01)
            self.critic = mlp(1, 1.0)
            self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))

        def value(self, x):
            return self.critic(x).squeeze(-1)

        def act(self, x, action=None):
            mean = self.actor(x)
            dist = torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))
            if action is None:
                action = dist.sample()
            return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.value(x)

    return Agent()


class IppoRunner(Runner):
    """The trained policy as an evaluation runner: each agent's deterministic action from its
    own observation (zero-padded to its kind's width), batched over episodes."""

    kind = "ippo"

    def __init__(self, agents: dict, groups: dict, options: dict, label: str = "IPPO"):
        super().__init__(label, "ippo", options, "decentralized PPO on the agents' own "
                                                 "observations")
        self.agents, self.groups = agents, groups

    def reset(self, task, n):
        pass

    def act(self, task, observations):
        import torch

        n = observations[0].shape[0]
        out = np.zeros((n, task.n_agents, 3))
        with torch.no_grad():
            for kind, idx in self.groups.items():
                width = self.agents[kind].actor[0].in_features
                for i in idx:
                    o = np.zeros((n, width), np.float32)
                    o[:, :observations[i].shape[1]] = observations[i]
                    a = self.agents[kind].actor(torch.as_tensor(o)).numpy()
                    out[:, i, :a.shape[1]] = np.clip(a, -1.0, 1.0)
        return out


def main(args: Args) -> dict:
    import torch

    from formation_env.envs.vector import FormationVectorEnv

    task, options = resolve_task(args.env, args.task, DEFAULT_TASK)
    seed_everything(args.seed, args.torch_threads)
    env = FormationVectorEnv(args.num_envs, task, view="grouped", autoreset_mode="SameStep",
                             **options)
    groups = env.groups
    out = run_dir(args.runs, task, "ippo", args.seed)
    agents, opts = {}, {}
    for kind in groups:
        obs_dim = env.single_observation_space[kind].shape[1]
        act_dim = env.single_action_space[kind].shape[1]
        agents[kind] = make_agent(obs_dim, act_dim, args.hidden, args.log_std_init)
        opts[kind] = torch.optim.Adam(agents[kind].parameters(), lr=args.learning_rate, eps=1e-5)
    B, T = args.num_envs, args.num_steps
    n_updates = max(1, args.total_timesteps // (B * T))
    buf = {k: {"obs": torch.zeros(T, B, idx.size, env.single_observation_space[k].shape[1]),
               "act": torch.zeros(T, B, idx.size, env.single_action_space[k].shape[1]),
               "logp": torch.zeros(T, B, idx.size), "val": torch.zeros(T, B, idx.size),
               "rew": torch.zeros(T, B, idx.size)} for k, idx in groups.items()}
    dones = torch.zeros(T, B)
    obs, _ = env.reset(seed=args.seed * 100_003)
    next_done = torch.zeros(B)
    ep_ret, ep_len = np.zeros(B), np.zeros(B, dtype=int)
    log = open(out / "progress.csv", "w", newline="")
    writer = csv.writer(log)
    writer.writerow(["env_steps", "wall_s", "episodes", "ep_return", "ep_length", "final_max_err",
                     "success", "collisions", "non_finite"])
    t0, steps, recent = time.perf_counter(), 0, []
    for update in range(n_updates):
        frac = 1.0 - update / n_updates
        for o in opts.values():
            o.param_groups[0]["lr"] = frac * args.learning_rate
        for t in range(T):
            dones[t] = next_done
            actions = {}
            with torch.no_grad():
                for k in groups:
                    x = torch.as_tensor(obs[k])
                    a, logp, _, v = agents[k].act(x)
                    buf[k]["obs"][t], buf[k]["act"][t] = x, a
                    buf[k]["logp"][t], buf[k]["val"][t] = logp, v
                    actions[k] = np.clip(a.numpy(), -1.0, 1.0)
            obs, reward, term, trunc, info = env.step(actions)
            steps += B
            done = term | trunc
            for k in groups:
                r = torch.as_tensor(info["agent_rewards"][k], dtype=torch.float32)
                if trunc.any():  # bootstrap a time limit from the final observation
                    idx_b = np.flatnonzero(trunc & ~term)
                    if idx_b.size:
                        fo = np.stack([info["final_obs"][b][k] for b in idx_b])
                        with torch.no_grad():
                            r[idx_b] += args.gamma * agents[k].value(torch.as_tensor(fo))
                buf[k]["rew"][t] = r
            ep_ret += reward
            ep_len += 1
            for b in np.flatnonzero(done):
                fi = info["final_info"]
                recent.append((ep_ret[b], ep_len[b], fi["max_error"][b], int(fi["reason"][b])))
                ep_ret[b], ep_len[b] = 0.0, 0
            next_done = torch.as_tensor(done, dtype=torch.float32)
        # GAE per agent, then one PPO update per kind
        for k, idx in groups.items():
            with torch.no_grad():
                next_val = agents[k].value(torch.as_tensor(obs[k]))
                adv = torch.zeros_like(buf[k]["rew"])
                last = torch.zeros(B, idx.size)
                for t in reversed(range(T)):
                    nonterm = 1.0 - (next_done if t == T - 1 else dones[t + 1])
                    nv = next_val if t == T - 1 else buf[k]["val"][t + 1]
                    delta = buf[k]["rew"][t] + args.gamma * nv * nonterm[:, None] - \
                        buf[k]["val"][t]
                    last = delta + args.gamma * args.gae_lambda * nonterm[:, None] * last
                    adv[t] = last
                ret = adv + buf[k]["val"]
            flat = {name: x.reshape(T * B * idx.size, *x.shape[3:])
                    for name, x in (("obs", buf[k]["obs"]), ("act", buf[k]["act"]),
                                    ("logp", buf[k]["logp"]), ("adv", adv), ("ret", ret),
                                    ("val", buf[k]["val"]))}
            n = flat["logp"].shape[0]
            mb = max(1, n // args.num_minibatches)
            for _ in range(args.update_epochs):
                perm = torch.randperm(n)
                for s in range(0, n, mb):
                    j = perm[s:s + mb]
                    _, logp, ent, v = agents[k].act(flat["obs"][j], flat["act"][j])
                    ratio = (logp - flat["logp"][j]).exp()
                    a = flat["adv"][j]
                    a = (a - a.mean()) / (a.std() + 1e-8)
                    pg = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip_coef,
                                                                 1 + args.clip_coef)).mean()
                    vl = 0.5 * ((v - flat["ret"][j]) ** 2).mean()
                    loss = pg + args.vf_coef * vl - args.ent_coef * ent.mean()
                    opts[k].zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(agents[k].parameters(), args.max_grad_norm)
                    opts[k].step()
        wall = time.perf_counter() - t0
        if recent:
            r = np.array(recent, dtype=float)
            ok = (r[:, 2] < 0.05) & (r[:, 3] == 3)
            writer.writerow([steps, f"{wall:.1f}", len(recent), f"{r[:, 0].mean():.3f}",
                             f"{r[:, 1].mean():.1f}", f"{r[:, 2].mean():.4g}",
                             f"{ok.mean():.3f}", int((r[:, 3] == 1).sum()),
                             int((r[:, 3] == 2).sum())])
            log.flush()
            print(f"steps {steps:>9,}  {steps / wall:>7,.0f}/s  episodes {len(recent):>4}  "
                  f"return {r[:, 0].mean():7.2f}  final max err {r[:, 2].mean():.4f} m  "
                  f"success {ok.mean():.0%}  collisions {int((r[:, 3] == 1).sum())}", flush=True)
            recent = []
        if args.time_limit_min is not None and wall > 60 * args.time_limit_min:
            break
    log.close()
    wall = time.perf_counter() - t0
    torch.save({"agents": {k: a.state_dict() for k, a in agents.items()}, "task": task,
                "options": options, "args": asdict(args)}, out / "policy.pt")
    summary = {"task": task, "env_steps": steps, "wall_s": wall,
               "env_steps_per_s": steps / wall, "run_dir": str(out)}
    if args.eval_seeds:
        from formation_env.evaluation import plan_evaluation, run_plan

        plan = plan_evaluation(list(args.compare), task, n_seeds=args.eval_seeds, options=options)
        plan.runners.append(IppoRunner(agents, groups, dict(options)))
        res = run_plan(plan)
        res.command = ("python baselines/ippo.py " + " ".join(sys.argv[1:])).strip()
        s = res.summaries[-1]
        summary["eval"] = {m: s[m] for m in ("success", "final_max", "settling", "energy")}
        summary["eval"]["collisions"] = s["collisions"]
        if args.results_dir is not None:
            res.write(args.results_dir, plots=False)
            print(res.markdown())
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    print(json.dumps(summary, indent=1, default=float))
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
