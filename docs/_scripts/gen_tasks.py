"""Generate one docs page per registered task, with a GIF rendered by the project.

Called by ``docs/conf.py`` at every build (``make docs``); also runnable alone::

    python docs/_scripts/gen_tasks.py          # -> docs/tasks/*.md, docs/_static/tasks/*.gif

Each page is built from the task registry (:mod:`formation_env.task_registry`), the env
(its spaces and observation layout) and the sections of the
:class:`~formation_env.envs.parallel.FormationParallelEnv` docstring (rewards, episode end). The
measured results come from the tables of ``docs/baselines.md``, ``docs/analytic-limits.md`` and
``baselines/RESULTS.md``, included by marker (never copied). The GIF shows the privileged
adaptive controller (residual mode, zero residual); a GIF is rendered again only when it is
missing or older than the code that draws it. The generated files are not tracked (.gitignore).
"""

from __future__ import annotations

import inspect
import os
import re
import sys
from pathlib import Path

import numpy as np

GIF_STEPS = 600  # one episode of the default 30 s
GIF_EVERY = 20  # a frame every 1 s of simulated time: 31 frames
GIF_SIZE = (320, 320)  # pixels
GIF_FPS = 6.0

# Where each task's measured results are, by marker: (file relative to docs/, marker name, title)
RESULTS = {
    "tetrahedron": [("baselines.md", "results-tetrahedron",
                     "Analytic and learned controllers (`make baselines`)"),
                    ("analytic-limits.md", "sweep-tetrahedron",
                     "Where the analytic controllers break (`make sweeps`)")],
    "digital_tetrahedron": [("baselines.md", "results-digital_tetrahedron",
                             "Analytic and learned controllers (`make baselines`)")],
    "hard_tetrahedron": [("../baselines/RESULTS.md", None,
                          "Analytic and SB3 residual controllers (`make baselines-sb3`)")],
    "paper_tetrahedron": [("../README.md", "demo-summary",
                           "The paper's Section V (`make demo`)")],
}


def env_sections() -> dict[str, str]:
    """The ``## Title`` sections of the ParallelEnv docstring, by title."""
    from formation_env.envs.parallel import FormationParallelEnv

    doc = inspect.cleandoc(FormationParallelEnv.__doc__)
    parts = re.split(r"^## (.+)$", doc, flags=re.M)
    return {parts[i].strip(): parts[i + 1].strip() for i in range(1, len(parts), 2)}


def as_markdown(section: str) -> str:
    """A docstring section as Markdown: paragraphs unwrapped (a line that starts with ``+`` or
    ``-`` inside a formula must not start a list), ``\\|`` plain inside code spans."""
    paragraphs = [" ".join(p.split()) for p in re.split(r"\n\s*\n", section)]
    code = re.compile(r"(``.+?``)")
    return "\n\n".join(
        "".join(c.replace("\\|", "|") if k % 2 else c for k, c in enumerate(code.split(p)))
        for p in paragraphs)


def _code(x) -> str:
    return f"`{x}`"


def render_gif(name: str, path: Path, policy=None, seed: int = 0) -> str:
    """Render one episode of task ``name`` into the GIF ``path``; a one-line summary.

    ``policy=None``: the privileged adaptive controller (residual mode, zero residual, the
    reference on the true state); otherwise a saved MLP policy (:func:`trained_runs`) in the
    env it was trained on. The summary names the episode's end by
    :func:`formation_env.reason_name`."""
    import imageio.v3 as iio

    import formation_env
    from formation_env.policies import ZeroPolicy
    from formation_env.rendering import FormationRenderer

    if policy is None:
        env = formation_env.parallel_env(name, action_mode="residual", reference="adaptive",
                                         reference_input="true", max_steps=GIF_STEPS)
        actor = ZeroPolicy(env)
    else:
        env = policy.make_env(max_steps=GIF_STEPS)
        actor = policy
    task = env.task
    edges, d = np.asarray(task.formation.edges), np.asarray(task.formation.d)
    renderer = FormationRenderer(task, "rgb_array", size=GIF_SIZE)

    def frame(step):
        q = env.state()[:3 * task.n_agents].reshape(task.n_agents, 3)
        e = np.linalg.norm(q[edges[:, 0]] - q[edges[:, 1]], axis=1) - d
        return renderer.render(q, e, step * env.config.dt)

    obs, infos = env.reset(seed=seed)
    if hasattr(actor, "reset"):
        actor.reset()
    frames, step = [frame(0)], 0
    while env.agents:
        obs, _, _, _, infos = env.step(actor.act(obs))
        step += 1
        if step % GIF_EVERY == 0 or not env.agents:
            frames.append(frame(step))
    renderer.close()
    env.close()
    err = max(float(np.abs(infos[a]["edge_errors"]).max()) for a in env.possible_agents)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames), duration=1000.0 / GIF_FPS, loop=0)
    return (f"{len(frames)} frames, seed {seed}, after {step * env.config.dt:.1f} s the largest "
            f"distance error is {err:.2g} m "
            f"({formation_env.reason_name(infos[env.possible_agents[0]]['reason'])})")


def trained_runs(runs_dir: Path) -> dict:
    """The newest saved run per task under ``runs_dir`` whose policy is an MLP in the package's
    format (``backend == "mlp"``: plain arrays, nothing is unpickled, so a run directory of
    unknown origin cannot run code at build time) acting on a ParallelEnv (the grouped and
    shared views), as ``{task: SavedPolicy}``."""
    from formation_env.saved import load_policy

    found = {}
    metas = sorted(runs_dir.rglob("model.json"), key=lambda p: p.stat().st_mtime) \
        if runs_dir.is_dir() else []
    for meta in metas:
        try:
            policy = load_policy(meta.parent, trust=False)
        except (ValueError, OSError):
            continue
        if policy.backend == "mlp" and policy.view in ("shared", "grouped"):
            found[policy.task] = policy  # the newest wins
    return found


def learned_note(policy) -> str:
    """What the learned GIF's caption says of the information a saved policy used: that it
    is privileged (:attr:`formation_env.saved.SavedPolicy.privileged`: a residual base on the
    true state, or a privileged teacher), or that it acts on the agents' observations."""
    why = policy.privileged
    if why == "privileged base":
        return ("**privileged**: a residual policy on a reference controller that acts on the "
                "true state inside every integrator stage")
    if why == "privileged teacher":
        return ("**privileged**: distilled from a teacher that acts on the true state (the "
                "policy itself acts on the agents' observations)")
    return "it acts on the agents' observations only"


def _stale(target: Path, sources: list[Path]) -> bool:
    return not target.exists() or any(s.stat().st_mtime > target.stat().st_mtime for s in sources)


def task_page(name: str, docs: Path, sections: dict[str, str], gif_note: str | None,
              learned: tuple[str, str, str] | None = None) -> str:
    """The Markdown (MyST) page of task ``name``; ``learned``: (run, note, information) of its
    learned GIF (:func:`learned_note`)."""
    import formation_env
    from formation_env.task_registry import describe, get_task

    spec, row = get_task(name), describe(name)
    env = formation_env.parallel_env(name)
    agents = env.possible_agents
    kinds = {}
    for a in agents:
        kinds.setdefault(a.split("_")[0], a)
    lines = [f"# `{name}`", "", spec.doc.replace("docs/analytic-limits.md",
                                                 "{doc}`../analytic-limits`"), ""]
    lines += ["| | |", "|---|---|",
              f"| agents | {row['agents']} ({row['planar']} planar + {row['free']} free): "
              f"{', '.join(_code(a) for a in agents)} |",
              f"| action dims (team) | {row['dims']} |",
              f"| formation edges | {row['edges']} |",
              "| RK4 substeps per period (by reference) | "
              + (", ".join(f"{k} {v}" for k, v in row["substeps"].items()) or "5 (default)") + " |",
              "| default options | " + (", ".join(f"`{k}={v!r}`" for k, v in row["options"].items())
                                       or "none (the env's defaults)") + " |",
              "| Gymnasium ids | " + (", ".join(_code(i) for i in row["gym_ids"][:2])
                                     + " (older: " + ", ".join(_code(i) for i in row["gym_ids"][2:])
                                     + ")" if row["gym_ids"] else "not registered") + " |", ""]
    lines += ["```python", "import formation_env", "",
              f'env = formation_env.parallel_env("{name}")', "obs, infos = env.reset(seed=0)",
              "```", ""]
    lines += ["## Spaces", "",
              "| agent kind | action space | observation space | observation entries |",
              "|---|---|---|---|"]
    for kind, a in kinds.items():
        lines.append(f"| {kind} (e.g. `{a}`) | `{env.action_space(a)}` | "
                     f"`{env.observation_space(a)}` | "
                     + ", ".join(_code(e) for e in env.obs_layout(a)) + " |")
    lines += ["", "Actions are in the agent's frame, in [-1, 1]; the observation blocks and the "
              "options that add to them are on {doc}`../environments`.", ""]
    env.close()
    for title in ("Rewards", "Episode End"):
        lines += [f"## {title.capitalize()}", "", as_markdown(sections[title]), ""]
    lines += ["## Results", ""]
    for file, marker, title in RESULTS.get(name, []):
        lines += [f"### {title}", "", "```{include} ../" + file]
        if marker:
            lines += [f":start-after: <!-- {marker}:start -->",
                      f":end-before: <!-- {marker}:end -->"]
        lines += ["```", ""]
    if name not in RESULTS:
        lines += ["No evaluation of this task is recorded yet. To measure the analytic "
                  "controllers on it (privileged and sampled):", "",
                  "<!-- docs-test: run; replace: --seeds 100 => --seeds 2 -->", "```bash",
                  f"formation-env evaluate --scenario {name} --seeds 100 --policies "
                  "zero adaptive ida-pbc gradient sampled:adaptive sampled:ida-pbc "
                  "sampled:gradient", "```", ""]
    lines += ["## The privileged adaptive controller", ""]
    if gif_note:
        lines += [f"![The adaptive controller on {name}](../_static/tasks/{name}.gif)", "",
                  "Residual mode with a zero residual: the embedded adaptive IDA-PBC controller "
                  "acting on the true state inside every integrator stage (privileged, "
                  f"continuous-time). Rendered at build time ({gif_note}).", ""]
    lines += ["## A learned policy", ""]
    if learned:
        path, note, information = learned
        lines += [f"![A learned policy on {name}](../_static/tasks/{name}-learned.gif)", "",
                  f"The saved run `{path}` on a held-out seed, rendered at build time ({note}); "
                  f"{information}.", ""]
    else:
        lines += ["No trained run was found at build time (`make docs` looks under `runs/`, "
                  "or `FORMATION_ENV_DOCS_RUNS`). To train a decentralized PPO policy on this "
                  "task, evaluate it against the analytic controllers and render it here:", ""]
    lines += ["<!-- docs-test: shell-only -->", "```bash",
              f"python -m baselines.vec_ppo --env formation_env/{spec.gym_name or 'Tetrahedron'}"
              f"-v1 --seed 0 --runs runs/{name}",
              f"formation-env evaluate --scenario {name} --seeds 100 --policies adaptive "
              f"sampled:adaptive runs/{name}/<run>",
              "make docs", "```", "",
              "and see {doc}`../tutorials/evaluate-your-policy` for rendering any policy.", ""]
    return "\n".join(lines)


def generate(docs: Path, gifs: bool = True) -> list[Path]:
    """Write ``docs/tasks/<name>.md`` for every registered task and ``docs/tasks/index.md``."""
    import formation_env
    from formation_env.task_registry import describe, tasks

    out = docs / "tasks"
    out.mkdir(exist_ok=True)
    sections = env_sections()
    root = Path(formation_env.__file__).parent
    sources = [root / "rendering.py", root / "task_registry.py", Path(__file__)]
    runs = trained_runs(Path(os.environ.get("FORMATION_ENV_DOCS_RUNS", docs.parent / "runs")))
    written = []
    index = ["# Tasks", "",
             "Every task is one entry of the task registry (`formation_env/task_registry.py`); "
             "these pages are generated from it at every build.", "",
             "| task | agents (planar+free) | action dims | edges | what it is |",
             "|---|---|---|---|---|"]
    for name in tasks():
        gif = docs / "_static" / "tasks" / f"{name}.gif"
        note = None
        if gifs:
            note_file = gif.with_suffix(".txt")
            if _stale(gif, sources) or not note_file.exists():
                note_file.parent.mkdir(parents=True, exist_ok=True)
                note_file.write_text(render_gif(name, gif))
            note = note_file.read_text()
        learned = None
        if gifs and name in runs:
            policy = runs[name]
            gif = docs / "_static" / "tasks" / f"{name}-learned.gif"
            note_file = gif.with_suffix(".txt")
            key = f"{policy.path}\n"
            if (_stale(gif, [*sources, policy.meta_path]) or not note_file.exists()
                    or not note_file.read_text().startswith(key)):
                note_file.write_text(key + render_gif(name, gif, policy, seed=10_000))
            learned = (str(policy.path.parent if policy.path.is_file() else policy.path),
                       note_file.read_text().split("\n", 1)[1], learned_note(policy))
        page = out / f"{name}.md"
        text = task_page(name, docs, sections, note, learned)
        if not page.exists() or page.read_text() != text:
            page.write_text(text)
        written.append(page)
        r = describe(name)
        index.append(f"| [`{name}`]({name}.md) | {r['agents']} ({r['planar']}+{r['free']}) | "
                     f"{r['dims']} | {r['edges']} | {tasks()[name].doc.split('. ')[0]}. |")
    index += ["", "`random_<N>` (2 <= N <= 20000) is a family: a seeded random minimally rigid "
              "framework of N agents (Henneberg 0-extensions), made on demand.", "",
              "```{toctree}", ":hidden:", "", *[p.stem for p in written], "```", ""]
    text = "\n".join(index)
    if not (out / "index.md").exists() or (out / "index.md").read_text() != text:
        (out / "index.md").write_text(text)
    return written


if __name__ == "__main__":
    pages = generate(Path(__file__).resolve().parents[1], gifs="--no-gifs" not in sys.argv)
    print(f"{len(pages)} task pages")
