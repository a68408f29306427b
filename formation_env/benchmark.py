"""Throughput benchmark: our envs side by side with MPE2, VMAS and JaxMARL in the same run.

Run ``python benchmarks/throughput.py`` or ``formation-env benchmark``. Every number is the
median of ``repeats`` timed repeats after a warm-up; peers come from the optional ``peers`` extra
and are skipped (with a note) when missing. The machine is shared: read the ratios, which are
measured side by side, rather than the absolute numbers.
"""

from __future__ import annotations

import json
import platform
import statistics
import time

import numpy as np

BATCH_SIZES = (1, 32, 1024, 8192)
SCALING_N = (10, 100, 1000)


def _median_time(fn, repeats: int) -> float:
    fn()  # warm-up (compilation, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def parallel_env_step(scenario="paper_tetrahedron", n_steps=2000, repeats=3, seed=0, **options):
    """Seconds per ``ParallelEnv.step`` (pre-sampled actions, reset when an episode ends)."""
    import formation_env

    options.setdefault("action_mode", "residual")
    env = formation_env.parallel_env(scenario, **options)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    acts = [{a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
             for a in env.possible_agents} for _ in range(64)]

    def run():
        for k in range(n_steps):
            if not env.agents:
                env.reset()
            env.step(acts[k % 64])

    t = _median_time(run, repeats)
    return {"name": f"formation_env ParallelEnv {scenario}", "settings": options,
            "median_s_per_call": t / n_steps, "steps_per_s": n_steps / t, "repeats": repeats}


def vec_env_step(num_envs: int, scenario="paper_tetrahedron", n_steps=None, repeats=3, seed=0,
                 **options):
    """Env-steps/s of :class:`~formation_env.envs.vector.FormationVecEnv` (centralized view)."""
    from formation_env.envs.vector import FormationVecEnv

    options.setdefault("action_mode", "residual")
    if n_steps is None:
        n_steps = max(5, min(2000, 200_000 // num_envs))
    venv = FormationVecEnv(num_envs, scenario, seed=seed, **options)
    venv.reset()
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1, 1, (8, num_envs, venv.action_space.shape[0])).astype(np.float32)

    def run():
        for k in range(n_steps):
            venv.step(acts[k % 8])

    t = _median_time(run, repeats)
    return {"name": f"formation_env VecEnv {scenario}", "settings": {"num_envs": num_envs,
                                                                    **options},
            "median_s_per_call": t / n_steps, "steps_per_s": num_envs * n_steps / t,
            "repeats": repeats}


def scaling(ns=SCALING_N, repeats=3, seed=0):
    """ParallelEnv step time on seeded random rigid formations of N agents."""
    out = []
    for n in ns:
        steps = max(20, 20_000 // n)
        out.append(parallel_env_step(f"random_{n}", n_steps=steps, repeats=repeats, seed=seed))
    return out


def _peer(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs), None
    except ImportError as exc:
        return None, str(exc)


def run_all(batch_sizes=BATCH_SIZES, scaling_ns=SCALING_N, repeats=3, quick=False,
            peers=True) -> dict:
    """Measure everything; returns a dict of results (also printed as tables by :func:`main`)."""
    try:
        import peers as peer_mod  # benchmarks/peers.py when run from benchmarks/
    except ImportError:
        peer_mod = None
        if peers:
            try:
                from benchmarks import peers as peer_mod  # run from the repository root
            except ImportError:
                peer_mod = None
    n_single = 500 if quick else 3000
    res: dict = {"machine": {"python": platform.python_version(), "cpu": platform.processor()
                             or platform.machine(), "cores": _cores()}, "notes": []}
    ours = parallel_env_step(n_steps=n_single, repeats=repeats)
    res["single"] = {"ours": ours}
    if peers and peer_mod is not None:
        mpe, why = _peer(peer_mod.mpe2_simple_spread_parallel, n_steps=n_single, repeats=repeats)
        res["single"]["mpe2"] = mpe
        if why:
            res["notes"].append(f"MPE2 skipped: {why}")
    res["batched"] = []
    for b in batch_sizes:
        row = {"num_envs": b, "ours": vec_env_step(b, repeats=repeats,
                                                   n_steps=(20 if quick else None))}
        if peers and peer_mod is not None:
            for key, fn in (("vmas", peer_mod.vmas_navigation),
                            ("jaxmarl", peer_mod.jaxmarl_simple_spread)):
                r, why = _peer(fn, num_envs=b, repeats=repeats)
                row[key] = r
                if why and why not in res["notes"]:
                    res["notes"].append(f"{key} skipped: {why}")
        res["batched"].append(row)
    res["scaling"] = scaling(scaling_ns, repeats=repeats)
    if peers and peer_mod is None:
        res["notes"].append("peers not importable: run from the repository root with the "
                            "'peers' extra installed")
    return res


def _cores():
    import os

    return os.cpu_count()


def _fmt(x):
    return "—" if x is None else f"{x:,.0f}"


def format_tables(res: dict) -> str:
    lines = [f"machine: {res['machine']}", ""]
    s = res["single"]
    ours = s["ours"]
    lines += ["| single env | steps/s | us/step |", "|---|---:|---:|",
              f"| formation_env ParallelEnv (paper_tetrahedron, residual, RK4 x10) | "
              f"{_fmt(ours['steps_per_s'])} | {ours['median_s_per_call'] * 1e6:.1f} |"]
    mpe = s.get("mpe2")
    if mpe:
        lines.append(f"| MPE2 simple_spread N=4, parallel, continuous | {_fmt(mpe['steps_per_s'])} "
                     f"| {mpe['median_s_per_call'] * 1e6:.1f} |")
        lines.append(f"\nratio ours/MPE2 = {ours['steps_per_s'] / mpe['steps_per_s']:.1f}x")
    lines += ["", "| num_envs | formation_env env-steps/s | VMAS navigation | JaxMARL simple_spread |"
              " ours/best peer |", "|---:|---:|---:|---:|---:|"]
    for row in res["batched"]:
        peers = [row.get(k) for k in ("vmas", "jaxmarl")]
        best = max((p["steps_per_s"] for p in peers if p), default=None)
        ratio = f"{row['ours']['steps_per_s'] / best:.2f}x" if best else "—"
        lines.append(f"| {row['num_envs']} | {_fmt(row['ours']['steps_per_s'])} | "
                     f"{_fmt(peers[0]['steps_per_s'] if peers[0] else None)} | "
                     f"{_fmt(peers[1]['steps_per_s'] if peers[1] else None)} | {ratio} |")
    lines += ["", "| N agents | us/step (ParallelEnv) |", "|---:|---:|"]
    sc = res["scaling"]
    for r, n in zip(sc, SCALING_N, strict=False):
        lines.append(f"| {n} | {r['median_s_per_call'] * 1e6:.1f} |")
    if len(sc) >= 3:
        lines.append(f"\nt(1000)/t(100) = {sc[2]['median_s_per_call'] / sc[1]['median_s_per_call']:.2f}")
    for note in res["notes"]:
        lines.append(f"\nnote: {note}")
    return "\n".join(lines)


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="few steps, for a smoke run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-peers", action="store_true", help="measure formation_env only")
    p.add_argument("--json", help="also write the raw results to this file")
    args = p.parse_args(argv)
    res = run_all(repeats=args.repeats, quick=args.quick, peers=not args.no_peers)
    print(format_tables(res))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
