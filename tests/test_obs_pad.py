"""``obs_pad``: every agent's neighbour slots padded to the largest degree of its kind.

The padded observation is the unpadded one (with the link blocks) with zero blocks inserted:
the same numbers on both backends, under every sensing option, and the same trajectories for
the controllers that read the observations.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import formation_env
from formation_env import task_registry
from formation_env.envs.layout import LINK, NBR, PAD_LINK, PAD_NBR
from formation_env.envs.task import EnvConfig, FormationTask
from formation_env.envs.vector import FormationVectorEnv
from formation_env.evaluation import make_runner, rollout

BACKENDS = ["numpy"] + (["numba"] if importlib.util.find_spec("numba") else [])
TASKS = [*task_registry.TASKS, "random_10"]
UNEQUAL = ("square", "hexagon", "random_10")  # agents of one kind of unequal degrees

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def kinds(task: FormationTask) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for i, nf in enumerate(task.n_free):
        out.setdefault(int(nf), []).append(i)
    return out


def real_columns(task: FormationTask, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Agent i's columns (in its own observation) of the blocks that are not padding, and of
    the padding blocks."""
    real, pad = [], []
    for blk in task.layout.blocks[i]:
        (pad if blk.name.startswith((PAD_NBR, PAD_LINK)) else real).extend(
            range(blk.offset, blk.stop))
    return np.array(real, dtype=int), np.array(pad, dtype=int)


@pytest.mark.parametrize("task_name", TASKS)
def test_padded_shapes_are_equal_within_a_kind(task_name):
    task = FormationTask(EnvConfig.make(task_name, backend="numpy", obs_pad=True))
    plain = FormationTask(EnvConfig.make(task_name, backend="numpy", obs_links=True))
    assert task.config.obs_links
    for idx in kinds(task).values():
        assert len({int(task.obs_dims[i]) for i in idx}) == 1
        width = max(int(plain.degree[i]) for i in idx)
        for i in idx:
            names = [blk.name for blk in task.layout.blocks[i]]
            deg = int(task.degree[i])
            slots = [n for n in names if n.startswith((NBR, PAD_NBR))]
            links = [n for n in names if n.startswith((LINK, PAD_LINK))]
            assert len(slots) == len(links) == width
            assert slots[deg:] == [f"{PAD_NBR}{k}" for k in range(deg, width)]
            assert links[deg:] == [f"{PAD_LINK}{k}" for k in range(deg, width)]
            # the padding slots follow the agent's own, in both runs of slots
            assert all(n.startswith(NBR) for n in slots[:deg])
            real, pad = real_columns(task, i)
            assert real.size == plain.obs_dims[i] and pad.size == 6 * (width - deg)
    env = formation_env.parallel_env(task_name, obs_pad=True)
    by_prefix: dict[str, set] = {}
    for a in env.possible_agents:
        by_prefix.setdefault(a.rsplit("_", 1)[0], set()).add(env.observation_space(a).shape)
    assert all(len(s) == 1 for s in by_prefix.values())
    if task_name not in UNEQUAL:  # already one shape per kind: padding adds nothing
        assert not task.layout.padded
        assert task.obs_total == plain.obs_total


def test_obs_pad_needs_the_link_blocks():
    assert EnvConfig.make("square", obs_pad=True).obs_links
    assert EnvConfig.make("square", obs_pad=True, obs_links=True).obs_links
    with pytest.raises(ValueError, match="obs_pad=True needs the link blocks.*obs_links=False"):
        EnvConfig.make("square", obs_pad=True, obs_links=False)
    with pytest.raises(TypeError, match="obs_pad"):
        EnvConfig.make("square", obs_pad=1)
    cfg = EnvConfig.make("square")
    assert cfg.obs_pad is False and cfg.sensing.obs_pad is False
    assert EnvConfig.make("square", obs_pad=True).sensing.obs_pad


def split(env_obs: dict, task: FormationTask) -> tuple[list, list]:
    real, pad = [], []
    for i, a in enumerate(task.names):
        r, p = real_columns(task, i)
        real.append(env_obs[a][..., r])
        pad.append(env_obs[a][..., p])
    return real, pad


OPTION_SETS = {
    "plain": {},
    "sensing": dict(dropout=0.3, obs_noise=0.05, obs_delay=2, sense_radius=4.0),
    "blocks": dict(obs_theta=True, obs_u_ref=True, obs_time=True, frame="local",
                   action_mode="residual"),
    "measured": dict(action_mode="residual", reference="pid", reference_input="measured",
                     obs_u_ref=True, obs_delay=1, dropout=0.2),
}


def run_parallel(task_name: str, steps: int, seed: int, **opts) -> list[dict]:
    env = formation_env.parallel_env(task_name, max_steps=steps + 5, **opts)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        if not env.agents:  # ended (a collision under random forces): both runs alike
            break
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
                   for a in env.possible_agents}
        obs, *_ = env.step(actions)
        out.append(obs)
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("options", list(OPTION_SETS), ids=list(OPTION_SETS))
@pytest.mark.parametrize("task_name", ["square", "hexagon", "random_10"])
def test_padded_observation_is_the_unpadded_one_with_zero_blocks(task_name, options, backend):
    opts = {**OPTION_SETS[options], "backend": backend}
    task = FormationTask(EnvConfig.make(task_name, obs_pad=True, **opts))
    assert task.layout.padded
    padded = run_parallel(task_name, 12, 3, obs_pad=True, **opts)
    plain = run_parallel(task_name, 12, 3, obs_links=True, **opts)
    for o_pad, o_plain in zip(padded, plain, strict=True):
        real, pad = split(o_pad, task)
        for i, a in enumerate(task.names):
            np.testing.assert_array_equal(real[i], o_plain[a], err_msg=a)
            assert pad[i].size == 0 or not np.any(pad[i]), a
            assert not np.signbit(pad[i]).any()  # exactly +0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_default_leaves_the_observation_unchanged(backend):
    """obs_pad=False is the layout without padding blocks, and obs_pad on a task whose kinds
    already share one shape changes nothing but turning the link blocks on."""
    for name in ("square", "tetrahedron"):
        a = FormationTask(EnvConfig.make(name, backend=backend))
        b = FormationTask(EnvConfig.make(name, backend=backend, obs_pad=False))
        assert a.layout == b.layout and not a.layout.padded
    a = run_parallel("tetrahedron", 5, 1, obs_pad=True, backend=backend)
    b = run_parallel("tetrahedron", 5, 1, obs_links=True, backend=backend)
    for x, y in zip(a, b, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


@pytest.mark.parametrize("spec", ["sampled:pid", "sampled:adaptive", "policy:adaptive"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_controllers_on_observations_give_the_same_trajectories(spec, backend):
    """The sampled analytic controllers and a distributed policy read the neighbour blocks by
    their offsets: padding changes nothing of their trajectories."""
    out = []
    for pad in (False, True):
        runner = make_runner(spec, {"backend": backend, "obs_pad": pad})
        assert FormationTask(EnvConfig.make("square", **runner.options)).layout.padded == pad
        out.append(rollout(runner, "square", [0, 1], t_final=2.0, compiled=False))
    a, b = out
    np.testing.assert_array_equal(a.q_first, b.q_first)
    np.testing.assert_array_equal(a.max_err, b.max_err)
    np.testing.assert_array_equal(a.rms_err, b.rms_err)
    assert a.reason == b.reason


@pytest.mark.parametrize("backend", BACKENDS)
def test_vector_env_grouped_view_is_aligned(backend):
    """In the grouped view every agent of a kind has its blocks at the same columns."""
    plain = FormationVectorEnv(2, "square", view="grouped", backend=backend, obs_links=True)
    padded = FormationVectorEnv(2, "square", view="grouped", backend=backend, obs_pad=True)
    o_plain, _ = plain.reset(seed=4)
    o_pad, _ = padded.reset(seed=4)
    task = padded.task
    assert o_pad["planar"].shape == (2, 4, int(task.obs_dims[0]))
    for g, i in enumerate(padded.groups["planar"]):
        real, pad = real_columns(task, int(i))
        d = int(plain.task.obs_dims[i])
        np.testing.assert_array_equal(o_pad["planar"][:, g][:, real], o_plain["planar"][:, g, :d])
        assert not np.any(o_pad["planar"][:, g][:, pad])


def test_sb3_shared_view_with_padding():
    from formation_env.envs.sb3 import FormationVecEnv

    env = FormationVecEnv(2, "hexagon", view="shared", seed=0, obs_pad=True)
    obs = env.reset()
    assert obs.shape[0] == 2 * 6 and np.isfinite(obs).all()
    env.step_async(np.zeros((12, 3), dtype=np.float32))
    obs, *_ = env.step_wait()
    assert np.isfinite(obs).all()


@st.composite
def padded_case(draw):
    task_name = draw(st.sampled_from(["square", "hexagon", "random_7", "random_10"]))
    opts = dict(
        frame=draw(st.sampled_from(["world", "local"])),
        obs_noise=draw(st.sampled_from([0.0, 0.1])),
        dropout=draw(st.sampled_from([0.0, 0.5])),
        sense_radius=draw(st.sampled_from([None, 3.0])),
        obs_delay=draw(st.integers(0, 2)),
        obs_theta=draw(st.booleans()), obs_u_ref=draw(st.booleans()),
        obs_time=draw(st.booleans()),
        action_mode=draw(st.sampled_from(["force", "residual"])),
        reference_input=draw(st.sampled_from(["true", "measured"])),
        init=draw(st.sampled_from(["fixed", "random"])),
    )
    return task_name, opts, draw(st.integers(0, 2**16))


@pytest.mark.skipif(len(BACKENDS) < 2, reason="needs numba")
@settings(deadline=None, max_examples=12, suppress_health_check=list(HealthCheck))
@given(case=padded_case())
def test_padding_across_backends(case):
    """On any sensing options and seed, both backends' padded observations are their unpadded
    ones with zero blocks, and the two backends agree."""
    task_name, opts, seed = case
    task = FormationTask(EnvConfig.make(task_name, backend="numpy", obs_pad=True, **opts))
    runs = {b: (run_parallel(task_name, 4, seed, obs_pad=True, backend=b, **opts),
                run_parallel(task_name, 4, seed, obs_links=True, backend=b, **opts))
            for b in BACKENDS}
    for backend, (padded, plain) in runs.items():
        for o_pad, o_plain in zip(padded, plain, strict=True):
            real, pad = split(o_pad, task)
            for i, a in enumerate(task.names):
                np.testing.assert_array_equal(real[i], o_plain[a], err_msg=f"{backend} {a}")
                assert pad[i].size == 0 or not np.any(pad[i])
    for o_nb, o_np in zip(runs["numba"][0], runs["numpy"][0], strict=True):
        for a in o_nb:
            np.testing.assert_allclose(o_nb[a], o_np[a], rtol=1e-5, atol=1e-5, err_msg=a)


@pytest.mark.parametrize("backend", BACKENDS)
def test_edge_errors_info_is_padded_with_zeros(backend):
    """With padding, each agent's ``edge_errors`` info has one entry per neighbour slot (its
    incident edges, then 0 per padding slot), so every agent of a kind has one info shape."""
    envs = [formation_env.parallel_env("hexagon", backend=backend, **o)
            for o in ({"obs_pad": True}, {"obs_links": True})]
    (_, i_pad), (_, i_plain) = (e.reset(seed=2) for e in envs)
    task = envs[0].task
    for i, a in enumerate(task.names):
        deg = int(task.degree[i])
        assert i_pad[a]["edge_errors"].shape == (int(task.degree.max()),)
        np.testing.assert_array_equal(i_pad[a]["edge_errors"][:deg], i_plain[a]["edge_errors"])
        assert not np.any(i_pad[a]["edge_errors"][deg:])
        for k in i_plain[a]:
            if k != "edge_errors":
                np.testing.assert_array_equal(i_pad[a][k], i_plain[a][k], err_msg=k)
