"""The observation layout is declared once (formation_env.envs.layout) and everything reads it."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

import formation_env
from formation_env import compiled
from formation_env.core.dynamics import to_body
from formation_env.envs.layout import NBR_SIZE, OBS_OPTIONS, OPTIONAL_BLOCKS, Block, ObsLayout
from formation_env.envs.task import STATS_FIELDS, EnvConfig, FormationTask, Stat
from formation_env.policies import AdaptivePolicy, IdaPbcPolicy

BACKENDS = ["numpy"] + (["numba"] if compiled.available() else [])
_BLOCK_FLAGS = tuple(flag for flag, _, _ in OPTIONAL_BLOCKS)
FLAG_SETS = [dict(zip(_BLOCK_FLAGS, bits, strict=True))
             for bits in itertools.product([False, True], repeat=len(_BLOCK_FLAGS))]


def _old_entries(task: FormationTask, i: int) -> list[str]:
    """What FormationTask.obs_layout wrote out by hand before the layout was declared."""
    cfg = task.config
    axes = "xy" if task.agents.planar[i] else "xyz"
    out = [f"v_{ax}" for ax in axes]
    for j in task.neighbours[i]:
        nm = task.names[j]
        out += [f"r_{nm}_x", f"r_{nm}_y", f"r_{nm}_z", f"err_{nm}"]
    if cfg.obs_theta:
        out += ["theta_x", "theta_y", "theta_z"]
    if cfg.obs_u_ref:
        out += [f"u_ref_{ax}" for ax in axes]
    if cfg.obs_time:
        out += ["time_left"]
    return out


@pytest.mark.parametrize("scenario", ["paper_tetrahedron", "square", "octahedron", "random_7"])
@pytest.mark.parametrize("flags", FLAG_SETS, ids=lambda f: "-".join(k for k, v in f.items() if v)
                         or "none")
def test_layout_names_sizes_and_offsets(scenario, flags):
    task = FormationTask(EnvConfig.make(scenario, backend="numpy", **flags))
    lay = task.layout
    assert isinstance(lay, ObsLayout) and lay.n_agents == task.n_agents
    env = formation_env.parallel_env(scenario, backend="numpy", **flags)
    start = 0
    for i, name in enumerate(task.names):
        assert lay.entries(i) == _old_entries(task, i)
        assert env.obs_layout(name) == _old_entries(task, i)
        assert task.obs_layout(i) == [(e, 1) for e in _old_entries(task, i)]
        # blocks tile the agent's observation in order
        k = 0
        for blk in lay.blocks[i]:
            assert blk.offset == k
            k = blk.stop
        assert k == lay.dims[i] == task.obs_dims[i] == env.observation_space(name).shape[0]
        nf, deg = int(task.n_free[i]), int(task.degree[i])
        old_dim = (nf + 4 * deg + 3 * flags["obs_theta"] + nf * flags["obs_u_ref"]
                   + flags["obs_time"])
        assert lay.dims[i] == old_dim
        assert lay.offset[i] == task.obs_off[i] == start
        start += old_dim
        names = [blk.name for blk in lay.blocks[i]]
        assert names[0] == "v" and lay.blocks[i][0].size == nf
        assert names[1:1 + deg] == [f"nbr:{task.names[j]}" for j in task.neighbours[i]]
        assert names[1 + deg:] == [n for f, n, _ in OPTIONAL_BLOCKS if flags[f]]
    assert lay.total == task.obs_total == start


@pytest.mark.parametrize("scenario", ["paper_tetrahedron", "square"])
def test_link_blocks_follow_the_optional_blocks(scenario):
    task = FormationTask(EnvConfig.make(scenario, backend="numpy", obs_time=True,
                                        obs_links=True))
    for i in range(task.n_agents):
        names = [blk.name for blk in task.layout.blocks[i]]
        deg = int(task.degree[i])
        assert names[-deg:] == [f"link:{task.names[j]}" for j in task.neighbours[i]]
        assert names[-deg - 1] == "time_left"
        ent = task.layout.entries(i)
        j = task.names[task.neighbours[i][0]]
        assert ent[-2 * deg:][:2] == [f"valid_{j}", f"age_{j}"]
    assert task.layout.link_starts().size == task.pair_i.size
    # on by default exactly when they carry information
    assert EnvConfig.make(scenario, dropout=0.1).obs_links
    assert EnvConfig.make(scenario, sense_radius=6.0).obs_links
    assert not EnvConfig.make(scenario).obs_links
    assert not EnvConfig.make(scenario, dropout=0.1, obs_links=False).obs_links


def test_every_column_is_written_exactly_once():
    task = FormationTask(EnvConfig.make("square", backend="numpy", obs_theta=True,
                                        obs_u_ref=True, obs_time=True))
    lay = task.layout
    cols = [lay.scatter(name)[2] for name in ("v", "theta", "u_ref", "time_left")]
    cols.append(lay.neighbour_starts()[:, None] + np.arange(NBR_SIZE))
    cols = np.concatenate([c.ravel() for c in cols])
    assert np.array_equal(np.sort(cols), np.arange(lay.total))
    assert np.array_equal(lay.starts("v"), task.obs_off)
    assert np.all(lay.starts("not a block") == -1)


def test_optional_blocks_are_declared_once():
    fields = {f.name: f for f in dataclasses.fields(EnvConfig)}
    names = [name for _, name, _ in OPTIONAL_BLOCKS]
    assert len(set(names)) == len(names) and not any(n == "v" or n.startswith("nbr:")
                                                      for n in names)
    for flag in OBS_OPTIONS:  # an EnvConfig option, off by default (links: automatic)
        assert fields[flag].default is (None if flag == "obs_links" else False)
    from formation_env.evaluation import INTERFACE_OPTIONS

    assert set(OBS_OPTIONS) <= set(INTERFACE_OPTIONS)  # a learned policy keeps what it observes
    with pytest.raises(TypeError, match="obs_time"):
        EnvConfig(obs_time=1)  # checked as a flag


@pytest.mark.parametrize("backend", BACKENDS)
def test_optional_blocks_hold_their_values(backend):
    """The fill code of every optional block: theta, u_ref (agent frame), time_left."""
    task = FormationTask(EnvConfig.make("tetrahedron", backend=backend, frame="local",
                                        obs_theta=True, obs_u_ref=True, obs_time=True,
                                        max_steps=50))
    rng = np.random.default_rng(1)
    b = task.sample(rng, 3)
    b.theta[...] = rng.uniform(0, 2, b.theta.shape)
    b.steps[:] = [0, 7, 49]
    obs = task.summarize(b).obs
    u_ref = to_body(task.reference_force(b), b.yaw)
    lay = task.layout
    for i in range(task.n_agents):
        o = obs[:, lay.offset[i]:lay.offset[i] + lay.dims[i]]
        nf = int(task.n_free[i])
        th, ur, tl = (lay.find(i, n) for n in ("theta", "u_ref", "time_left"))
        np.testing.assert_array_equal(o[:, th.offset:th.stop], b.theta[:, i].astype(np.float32))
        np.testing.assert_array_equal(o[:, ur.offset:ur.stop], u_ref[:, i, :nf].astype(np.float32))
        np.testing.assert_array_equal(o[:, tl.offset], np.float32([1.0, 43 / 50, 1 / 50]))


def test_block_entry_names():
    assert Block("v", 2, 0).entries == ("v_x", "v_y")
    assert Block("nbr:free_0", 4, 2).entries == ("r_free_0_x", "r_free_0_y", "r_free_0_z",
                                                 "err_free_0")
    assert Block("time_left", 1, 9).entries == ("time_left",)
    assert Block("wide", 5, 0).entries == tuple(f"wide_{k}" for k in range(5))


def test_policies_read_the_layout():
    """Optional blocks shift nothing the policies parse: same forces with and without them."""
    plain = formation_env.parallel_env("tetrahedron")
    extra = formation_env.parallel_env("tetrahedron", obs_u_ref=True, obs_time=True)
    o1, _ = plain.reset(seed=5)
    o2, _ = extra.reset(seed=5)
    for cls in (IdaPbcPolicy, AdaptivePolicy):
        f1, f2 = cls(plain).forces(o1), cls(extra).forces(o2)
        for a in plain.possible_agents:
            np.testing.assert_array_equal(f1[a], f2[a])
    # with obs_theta the adaptive policy reads the estimate from its block (0 at reset, as the
    # policy's own estimate)
    env = formation_env.parallel_env("tetrahedron", obs_theta=True, obs_time=True)
    obs, _ = env.reset(seed=5)
    pol = AdaptivePolicy(env)
    assert pol.theta_at == [env.task.layout.find(i, "theta").offset for i in range(4)]
    f1, f2 = AdaptivePolicy(plain).forces(o1), pol.forces(obs)
    for a in plain.possible_agents:
        np.testing.assert_array_equal(f1[a], f2[a])


def test_stats_columns_are_named():
    assert STATS_FIELDS == ("kinetic", "spring", "estimate", "gravity", "min_distance",
                            "max_abs_state", "team_reward")
    assert [int(s) for s in Stat] == list(range(len(STATS_FIELDS)))
    task = FormationTask(EnvConfig.make("paper_tetrahedron", backend="numpy"))
    s = task.summarize(task.sample(np.random.default_rng(0), 2))
    np.testing.assert_array_equal(s.stat("team_reward"), -np.mean(s.err ** 2, axis=-1))
    np.testing.assert_array_equal(s.stat(Stat.MIN_DISTANCE), s.stats[:, 4])
