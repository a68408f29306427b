"""``formation-env replay``: the episode viewer page, its sources, and the page in a real browser.

The browser tests drive Debian's ``chromium`` (``/usr/bin/chromium``) with Playwright's Python
package (the ``viewer`` extra), headless and offline; they are skipped, saying which, where either
is missing. The page is opened from a file: nothing is fetched.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import formation_env
from formation_env import replay
from formation_env.cli import main
from formation_env.evaluation import plan_evaluation, rollout

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def sim_npz(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "run.npz"
    assert main(["simulate", "--controller", "adaptive", "--t-final", "3", "--out",
                 str(out), "--no-progress"]) == 0
    return out


def test_from_simulation_reads_the_record_and_its_scenario(sim_npz):
    rec = replay.from_simulation(sim_npz)
    scen = formation_env.paper_tetrahedron()
    with np.load(sim_npz) as data:
        np.testing.assert_array_equal(rec.q, data["q"])
        np.testing.assert_array_equal(rec.dist_err, data["dist_err"])
        np.testing.assert_array_equal(rec.V, data["V"])
    np.testing.assert_array_equal(rec.edges, scen.formation.edges)
    np.testing.assert_array_equal(rec.planar, scen.agents.planar)
    # the stored distance errors are those of the positions and the scenario's d_k
    z = rec.q[:, rec.edges[:, 0]] - rec.q[:, rec.edges[:, 1]]
    np.testing.assert_allclose(np.linalg.norm(z, axis=-1) - rec.d, rec.dist_err, atol=1e-9)


def test_from_simulation_rebuilds_a_seeded_random_formation(tmp_path):
    """A random_<N> record names its seed; the rebuilt formation is the simulated one."""
    out = tmp_path / "r.npz"
    assert main(["simulate", "--scenario", "random_6", "--seed", "3", "--t-final", "1",
                 "--out", str(out), "--no-progress"]) == 0
    rec = replay.from_simulation(out)
    z = rec.q[:, rec.edges[:, 0]] - rec.q[:, rec.edges[:, 1]]
    np.testing.assert_allclose(np.linalg.norm(z, axis=-1) - rec.d, rec.dist_err, atol=1e-9)
    assert rec.planar.shape == (6,)


@pytest.mark.parametrize("seed", [10_000, 10_003])  # 10_003 diverges at 0.3 s
def test_recorded_episode_is_the_evaluated_one(seed):
    """The replayed episode of a policy and seed is the one ``evaluate`` rolls out (same
    stepper, same seed): the same positions and the same max error at every period, up to its
    end (where the evaluation holds its values)."""
    rec = replay.record_episode("sampled:adaptive", "tetrahedron", seed, t_final=5.0)
    plan = plan_evaluation(["sampled:adaptive"], "tetrahedron", n_seeds=1, seed_start=seed,
                           t_final=5.0)
    ep = rollout(plan.runners[0], plan.env_scenario, plan.seeds, plan.t_final, compiled=False)
    k = rec.n_frames
    assert k == ep.t.size if ep.reason[0] == "time_limit" else 2 <= k < ep.t.size
    if ep.reason[0] != "time_limit":
        assert f"(ended: {ep.reason[0]} at {rec.t[-1]:.2f} s)" in rec.title
    np.testing.assert_allclose(rec.t, ep.t[:k])
    np.testing.assert_array_equal(rec.q, ep.q_first[:k])
    np.testing.assert_allclose(np.abs(rec.dist_err).max(-1), ep.max_err[:k, 0], rtol=1e-12)
    # and the seed is the ParallelEnv's reset(seed=...)
    env = formation_env.parallel_env("tetrahedron")
    env.reset(seed=seed)
    np.testing.assert_array_equal(rec.q[0], env.positions)


def test_thinned_keeps_first_and_last_frames():
    rec = replay.record_episode("zero", "triangle", 10_000, t_final=10.0)
    assert rec.n_frames == 201
    thin = rec.thinned(50)
    assert 2 <= thin.n_frames <= 50
    assert thin.t[0] == rec.t[0] and thin.t[-1] == rec.t[-1]
    np.testing.assert_array_equal(thin.q[-1], rec.q[-1])
    assert rec.thinned(500) is rec


def test_recording_rejects_bad_shapes_and_non_finite_positions():
    rec = replay.record_episode("zero", "triangle", 10_000, t_final=0.5)
    with pytest.raises(ValueError, match=r"q must have shape \(T, N, 3\)"):
        replay.Recording(rec.title, rec.t, rec.q[:, :2], rec.edges, rec.d, rec.dist_err,
                         rec.planar, rec.names)
    q = rec.q.copy()
    q[3, 1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite positions"):
        replay.Recording(rec.title, rec.t, q, rec.edges, rec.d, rec.dist_err, rec.planar,
                         rec.names)


def test_page_is_self_contained(sim_npz):
    html = replay.render_html(replay.from_simulation(sim_npz))
    # nothing to fetch: no external script, stylesheet, image or font
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", html)
    assert "<script src" not in html and "@import" not in html and "url(" not in html
    urls = set(re.findall(r"https?://[^\s\"'<>]+", html))
    assert urls <= {"http://www.w3.org/2000/svg"}  # the SVG namespace, a name, not a request
    data = json.loads(re.search(r"const DATA = (\{.*?\});\n", html).group(1))
    assert len(data["names"]) == 4 and len(data["q"]) == len(data["t"]) == 301


def test_title_and_data_cannot_end_the_script():
    rec = replay.record_episode("zero", "triangle", 10_000, t_final=0.5)
    evil = replay.Recording("</script><b>x</b>", rec.t, rec.q, rec.edges, rec.d, rec.dist_err,
                            rec.planar, ("</script>", "b", "c"))
    html = replay.render_html(evil)
    assert html.count("</script>") == 1  # the page's own
    assert "&lt;/script&gt;" in html


def test_cli_replay_of_a_simulation_and_of_an_episode(sim_npz, tmp_path, capsys):
    assert main(["replay", str(sim_npz), "--out", str(tmp_path / "sim.html")]) == 0
    assert (tmp_path / "sim.html").stat().st_size > 10_000
    assert main(["replay", "--policy", "adaptive", "--task", "triangle", "--seed", "3",
                 "--t-final", "2", "--out", str(tmp_path / "ep.html")]) == 0
    out = capsys.readouterr().out
    assert "triangle / adaptive / seed 3: 41 samples over 2.00 s, 41 frames" in out


@pytest.mark.parametrize("argv, message", [
    ([], r"give either a simulate \.npz or --policy SPEC \(not both\), got neither"),
    (["x.npz", "--policy", "zero"], "not both"),
    (["{npz}", "--task", "triangle"], "argument --task: applies to --policy only"),
    (["{npz}", "--trust-pickle"], "argument --trust-pickle: applies to --policy only"),
    (["--policy", "nonsense"], "argument --policy: unknown policy spec 'nonsense'"),
    (["--policy", "zero", "--seed", "-1"], "argument --seed"),
    (["--policy", "zero", "--set", "u_sat=-3"], "argument --set: env option u_sat=-3"),
    (["{missing}"], "argument npz:"),
    (["{not_npz}"], "argument npz: .* not an .npz file written by formation-env simulate"),
])
def test_cli_replay_bad_input_is_one_line(argv, message, sim_npz, tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    subs = {"{npz}": str(sim_npz), "{missing}": str(tmp_path / "none.npz"),
            "{not_npz}": str(bad)}
    with pytest.raises(SystemExit) as exc:
        main(["replay", *[subs.get(a, a) for a in argv], "--out", str(tmp_path / "o.html")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert re.search(message, err), err


# -- in a real browser --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright is not installed (the viewer extra)")
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install chromium)")
    exe = CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        yield b
        b.close()


def open_page(browser, html_path: Path):
    page = browser.new_page(viewport={"width": 1120, "height": 700})
    problems = []
    page.on("console", lambda m: problems.append(f"{m.type}: {m.text}")
            if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))
    page.on("request", lambda r: problems.append(f"request: {r.url}")
            if not r.url.startswith(("file:", "data:")) else None)
    page.goto(html_path.as_uri())
    page.wait_for_function("window.formationViewer !== undefined")
    return page, problems


def positions(state) -> np.ndarray:
    return np.array([[m["x"], m["y"]] for m in state["markers"]])


@pytest.mark.parametrize("task, policy", [("tetrahedron", "sampled:adaptive"),
                                          ("octahedron", "adaptive"),
                                          ("hexagon", "zero")])
def test_page_in_chromium_draws_one_marker_per_agent_and_the_slider_moves_them(
        browser, tmp_path, task, policy):
    rec = replay.record_episode(policy, task, 10_000, t_final=6.0)
    path = replay.write_html(rec, tmp_path / "ep.html")
    page, problems = open_page(browser, path)
    s0 = page.evaluate("window.formationViewer.state()")
    n = len(rec.names)
    assert s0["frame"] == 0 and s0["frames"] == rec.n_frames
    assert [m["name"] for m in s0["markers"]] == list(rec.names)
    assert [m["planar"] for m in s0["markers"]] == [bool(x) for x in rec.planar]
    assert page.locator("#scene").get_attribute("data-markers") == str(n)
    box = page.locator("#scene").bounding_box()
    p0 = positions(s0)
    assert ((p0 >= 0) & (p0 <= [box["width"], box["height"]])).all(), p0

    page.locator("#slider").fill("60")  # as a user drags it: an input event
    s1 = page.evaluate("window.formationViewer.state()")
    assert s1["frame"] == 60 and s1["t"] == pytest.approx(rec.t[60], abs=1e-4)
    moved = np.linalg.norm(positions(s1) - p0, axis=1)
    world = np.linalg.norm(rec.q[60] - rec.q[0], axis=1)
    assert (moved[world > 0.05] > 0.5).all(), (moved, world)  # every agent that moved moved
    assert "t = " + f"{rec.t[60]:.2f}" in page.locator("#time").inner_text()
    assert problems == []


def test_page_in_chromium_rotates_zooms_and_plays(browser, tmp_path, sim_npz):
    path = replay.write_html(replay.from_simulation(sim_npz), tmp_path / "sim.html")
    page, problems = open_page(browser, path)
    s0 = page.evaluate("window.formationViewer.state()")
    box = page.locator("#scene").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 120, cy + 30, steps=6)
    page.mouse.up()
    s1 = page.evaluate("window.formationViewer.state()")
    assert s1["frame"] == 0 and s1["camera"]["yaw"] == pytest.approx(s0["camera"]["yaw"] + 1.2)
    assert np.abs(positions(s1) - positions(s0)).max() > 5
    page.mouse.wheel(0, -500)  # zoom in: the markers spread out from the centre
    s2 = page.evaluate("window.formationViewer.state()")
    assert s2["camera"]["zoom"] > 1.5
    spread = [np.ptp(positions(s), axis=0).sum() for s in (s1, s2)]
    assert spread[1] > 1.5 * spread[0]
    page.locator("#play").click()
    page.wait_for_function("window.formationViewer.state().frame > 10", timeout=10_000)
    assert page.locator("#play").inner_text() == "Pause"
    page.locator("#play").click()
    assert not page.evaluate("window.formationViewer.state().playing")
    assert problems == []


def test_docs_python_blocks_run(tmp_path, monkeypatch):
    """Every ```python block of docs/replay.md runs (the ```sh blocks are shell usage)."""
    doc = Path(__file__).resolve().parents[1] / "docs" / "replay.md"
    blocks = re.findall(r"^```python\n(.*?)^```", doc.read_text(), re.M | re.S)
    assert blocks
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        exec(compile(code, str(doc), "exec"), {"__name__": "docs_replay"})
