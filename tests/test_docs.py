"""Every code block of the README and of the docs pages runs (or is marked as shell-only setup).

A fenced block is classified by the HTML comment on the line right before it
(``docs/development.md`` lists the markers):

- ``<!-- docs-test: shell-only -->``: setup or a long run, not executed here;
- ``<!-- docs-test: run -->``: a shell block, run line by line with ``formation-env`` run as
  its console script runs (the working directory not on ``sys.path``), ``python`` as this
  interpreter, and leading ``VAR=value`` words as the line's environment;
- ``<!-- docs-test: file NAME -->``: the block is written to ``NAME`` (a module a later block
  imports);
- ``; replace: A => B | C => D``: tiny budgets for the test; each ``A`` must occur in the block,
  so that a marker cannot go stale silently;
- ``; requires M1, M2``: the block is left out when a module does not import (an optional
  extra missing, or installed against other versions).

Unmarked ``python`` blocks run, one namespace per page, in page order; a block in any other
language must be marked, except ``text`` (output shown, not code) and the Sphinx directives
(``{toctree}``, ``{include}``, ``{eval-rst}``). Each page runs in its own scratch directory that
links ``baselines/``, ``benchmarks/`` and ``examples/``, so relative paths work and nothing is
written into the checkout. ``docs/trainers.md`` is run by ``tests/test_scale_out.py`` (with its
extras and Ray); the generated task pages are built here from the registry.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_scripts"))

import gen_tasks  # noqa: E402

# run by tests/test_scale_out.py, which starts Ray and knows each snippet's extra
ELSEWHERE = {DOCS / "trainers.md"}
# Sphinx directives and shown output: not code
NOT_CODE = {"text", "{toctree}", "{include}", "{eval-rst}"}
TIMEOUT_S = 600

FENCE = re.compile(r"^(?P<marker><!-- docs-test: (?P<spec>.*?) -->\n)?```(?P<lang>[^\n]*)\n"
                   r"(?P<code>.*?)^```[ \t]*$", re.M | re.S)


@dataclass
class Block:
    """One fenced code block of a page."""

    page: str
    line: int
    lang: str
    code: str
    mode: str  # "python", "run", "file", "shell-only" or "not-code"
    name: str | None = None
    replace: list[tuple[str, str]] = field(default_factory=list)
    requires: list[str] = field(default_factory=list)

    def tiny(self) -> str:
        """The code with the test's replacements (each must match)."""
        code = self.code
        for old, new in self.replace:
            assert old in code, f"{self.page}:{self.line}: replace {old!r} matches nothing"
            code = code.replace(old, new)
        return code


def parse_marker(spec: str | None) -> dict:
    """``"run; replace: A => B | C => D; requires torchrl"`` -> its parts."""
    out = {"mode": None, "name": None, "replace": [], "requires": []}
    if spec is None:
        return out
    for part in (p.strip() for p in spec.split(";")):
        if part.startswith("replace:"):
            for pair in part[len("replace:"):].split(" | "):
                old, sep, new = pair.partition(" => ")
                assert sep, f"replace needs 'A => B', got {pair!r}"
                out["replace"].append((old.strip(), new.strip()))
        elif part.startswith("requires "):
            out["requires"] = [m.strip() for m in part[len("requires "):].split(",")]
        elif part.startswith("file "):
            out["mode"], out["name"] = "file", part[len("file "):].strip()
        elif part in ("run", "shell-only"):
            out["mode"] = part
        else:
            raise AssertionError(f"unknown docs-test marker part {part!r}")
    return out


def blocks(text: str, page: str) -> list[Block]:
    out = []
    for m in FENCE.finditer(text):
        lang = m.group("lang").strip().split()[0] if m.group("lang").strip() else ""
        spec = parse_marker(m.group("spec"))
        mode = spec["mode"]
        if mode is None:
            mode = ("python" if lang in ("python", "py") else
                    "not-code" if lang in NOT_CODE else None)
        line = text[: m.start("lang")].count("\n") + 1
        assert mode is not None, (f"{page}:{line}: a ```{lang or '(no language)'} block must be "
                                  "marked <!-- docs-test: run --> or <!-- docs-test: shell-only -->")
        out.append(Block(page, line, lang, m.group("code"), mode, spec["name"], spec["replace"],
                         spec["requires"]))
    return out


def task_pages() -> dict[str, str]:
    """The generated task pages' text (without rendering their GIFs)."""
    sections = gen_tasks.env_sections()
    import formation_env

    return {f"docs/tasks/{n}.md": gen_tasks.task_page(n, DOCS, sections, None)
            for n in formation_env.tasks()}


def pages() -> dict[str, str]:
    out = {"README.md": (ROOT / "README.md").read_text()}
    for p in sorted(DOCS.rglob("*.md")):
        rel = p.relative_to(ROOT)
        if p in ELSEWHERE or rel.parts[1] in ("_build", "_generated", "tasks"):
            continue
        out[str(rel)] = p.read_text()
    return out


PAGES = pages()


def _importable(module: str) -> bool:
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


def _scratch(tmp_path: Path) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    for d in ("baselines", "benchmarks", "examples"):
        (tmp_path / d).symlink_to(ROOT / d)
    return tmp_path


def _shell_lines(code: str) -> list[str]:
    """A shell block's commands: continuation lines joined, comments dropped."""
    code = re.sub(r"\\\n\s*", " ", code)
    lines = []
    for line in code.splitlines():
        line = line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else ""
        if line:
            lines.append(line)
    return lines


def run_page(page: str, text: str, tmp_path: Path) -> int:
    """Run every block of a page in a scratch directory; the number of blocks executed.

    A block whose ``requires`` names a missing module is left out (the page is skipped when
    that leaves nothing to run). The task and controller registries are restored afterwards,
    so that a page that adds to them leaves the other tests as they were."""
    from formation_env.core import controllers, presets
    from formation_env.task_registry import TASKS

    page_blocks = blocks(text, page)
    cwd = _scratch(tmp_path / "cwd")
    # ``formation-env`` as its console script runs: sys.path[0] is the script's directory, not
    # the working directory (a shell block that needs the latter sets PYTHONPATH itself)
    launcher = tmp_path / "bin" / "formation-env"
    launcher.parent.mkdir()
    launcher.write_text("import sys\nfrom formation_env.cli import main\nsys.exit(main())\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    namespace = {"__name__": "__docs__"}
    ran, missing = 0, []
    saved = [(reg, dict(reg)) for reg in (TASKS, presets.PRESETS, controllers.CONTROLLERS)]
    old_cwd, old_path = os.getcwd(), list(sys.path)
    os.chdir(cwd)
    sys.path[:0] = [str(cwd), str(ROOT)]
    try:
        for b in page_blocks:
            where = f"{page}:{b.line}"
            lacking = [m for m in b.requires if not _importable(m)]
            if lacking:
                missing += lacking
                continue
            if b.mode == "file":
                (cwd / b.name).write_text(b.tiny())
            elif b.mode == "python":
                exec(compile(b.tiny(), where, "exec"), namespace)
                ran += 1
            elif b.mode == "run":
                for line in _shell_lines(b.tiny()):
                    argv, line_env = shlex.split(line), dict(env)
                    while re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", argv[0]):  # VAR=value command
                        name, _, value = argv.pop(0).partition("=")
                        line_env[name] = (os.pathsep.join([value, env["PYTHONPATH"]])
                                          if name == "PYTHONPATH" else value)
                    if argv[0] == "formation-env":
                        argv = [sys.executable, str(launcher), *argv[1:]]
                    elif argv[0] == "python":
                        argv = [sys.executable, *argv[1:]]
                    res = subprocess.run(argv, cwd=cwd, env=line_env, capture_output=True,
                                         text=True, timeout=TIMEOUT_S)
                    assert res.returncode == 0, (f"{where}: {line!r} exited {res.returncode}:\n"
                                                 f"{res.stderr[-3000:]}")
                ran += 1
    finally:
        os.chdir(old_cwd)
        sys.path[:] = old_path
        for reg, content in saved:
            reg.clear()
            reg.update(content)
    if ran == 0 and missing:
        pytest.skip(f"{page} needs {', '.join(sorted(set(missing)))} (an optional extra)")
    return ran


@pytest.mark.parametrize("page", list(PAGES))
def test_page_code_blocks_run(page, tmp_path):
    run_page(page, PAGES[page], tmp_path)


def test_task_page_code_blocks_run(tmp_path):
    """The generated task pages: every block marked or run (one page run, the rest parsed)."""
    generated = task_pages()
    for page, text in generated.items():
        blocks(text, page)
    assert run_page("docs/tasks/tetrahedron.md", generated["docs/tasks/tetrahedron.md"],
                    tmp_path) >= 1


def test_every_fence_is_found():
    """The block parser sees every fence of every page (an odd fence would hide blocks)."""
    for page, text in {**PAGES, **task_pages()}.items():
        fences = len(re.findall(r"^```", text, re.M))
        assert fences == 2 * len(blocks(text, page)), page


def test_readme_is_short_and_keeps_its_markers():
    text = PAGES["README.md"]
    assert len(text.splitlines()) <= 300
    for marker in ("demo-summary", "tasks", "baselines", "bench"):
        assert text.count(f"<!-- {marker}:start -->") == 1 == text.count(f"<!-- {marker}:end -->")


def test_readme_links_point_at_files():
    """Relative links of the README name files of the checkout (or what make docs generates)."""
    generated = ("docs/_static/tasks/", "docs/tasks/")
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", PAGES["README.md"]):
        if "://" in target or target.startswith(generated):
            continue
        assert (ROOT / target).exists(), target


def test_markers_are_checked():
    """The checks above can fail: an unmarked shell block, a stale replacement."""
    with pytest.raises(AssertionError, match="must be marked"):
        blocks("```bash\nmake demo\n```\n", "x.md")
    (b,) = blocks("<!-- docs-test: run; replace: --seeds 9 => --seeds 1 -->\n```bash\n"
                  "formation-env tasks\n```\n", "x.md")
    with pytest.raises(AssertionError, match="matches nothing"):
        b.tiny()


def test_learned_policy_gif_from_a_trained_run(tmp_path):
    """A trained run under the runs directory gets its GIF on the task page."""
    pytest.importorskip("torch", reason="baselines/vec_ppo.py needs torch (extra 'train')")
    pytest.importorskip("imageio", reason="GIFs need imageio (extra 'plot')")
    from baselines import vec_ppo

    summary = vec_ppo.main(vec_ppo.Args(
        task="tetrahedron", runs=str(tmp_path / "runs"), total_timesteps=1024, num_envs=4,
        num_steps=64, eval_every=512, val_seeds=2, eval_seeds=2, compare=("zero",),
        hyperparams="none"))
    runs = gen_tasks.trained_runs(tmp_path / "runs")
    assert list(runs) == ["tetrahedron"]
    assert Path(runs["tetrahedron"].path).resolve().is_relative_to(
        Path(summary["run_dir"]).resolve())
    gif = tmp_path / "learned.gif"
    note = gen_tasks.render_gif("tetrahedron", gif, runs["tetrahedron"], seed=10_000)
    import imageio.v3 as iio

    frames = iio.imread(gif)
    assert frames.shape[0] >= 2 and frames.shape[1:3] == gen_tasks.GIF_SIZE[::-1]
    assert "seed 10000" in note
    page = gen_tasks.task_page("tetrahedron", DOCS, gen_tasks.env_sections(), "n",
                               ("runs/x", note, gen_tasks.learned_note(runs["tetrahedron"])))
    assert "tetrahedron-learned.gif" in page and "No trained run" not in page
    assert "No trained run" in gen_tasks.task_page("tetrahedron", DOCS,
                                                   gen_tasks.env_sections(), "n")


# -- the docstrings the API reference is built from ------------------------------------------
API_MODULES = ["formation_env", "formation_env.task_registry", "formation_env.registration",
               "formation_env.envs", "formation_env.envs.parallel", "formation_env.envs.gym_env",
               "formation_env.envs.vector", "formation_env.envs.task", "formation_env.envs.layout",
               "formation_env.policies", "formation_env.saved", "formation_env.evaluation",
               "formation_env.evaluation.specs", "formation_env.evaluation.rollouts",
               "formation_env.evaluation.statistics", "formation_env.evaluation.report",
               "formation_env.evaluation.plan",
               "formation_env.sweep", "formation_env.core", "formation_env.core.params",
               "formation_env.core.presets", "formation_env.core.graph",
               "formation_env.core.dynamics", "formation_env.core.controllers",
               "formation_env.core.integrate", "formation_env.core.simulate",
               "formation_env.compiled", "formation_env.compiled.jit",
               "formation_env.compiled.threads", "formation_env.compiled.rows",
               "formation_env.compiled.lanes", "formation_env.compiled.loop",
               "formation_env.compiled.observe", "formation_env.compiled.reduce",
               "formation_env.compiled.period", "formation_env.compiled.dispatch",
               "formation_env.compiled.specialise"]


def _docstrings(module):
    """(qualified name, docstring) of a module and of what it defines (classes' members too)."""
    import inspect

    out = [(module.__name__, module.__doc__ or "")]
    for name, obj in vars(module).items():
        if getattr(obj, "__module__", None) != module.__name__ or name.startswith("_"):
            continue
        out.append((f"{module.__name__}.{name}", inspect.getdoc(obj) or ""))
        if inspect.isclass(obj):
            for member, value in vars(obj).items():
                doc = getattr(value, "__doc__", None)
                if not member.startswith("_") and isinstance(doc, str) and callable(value):
                    out.append((f"{module.__name__}.{name}.{member}", inspect.cleandoc(doc)))
    return out


def test_docstrings_are_valid_markup():
    """Every docstring of the API reference parses as reStructuredText without a warning, as the
    docs build reads it (napoleon for the numpydoc sections, the Markdown tables of the env
    docstrings converted as ``docs/conf.py`` does). The strict ``make docs`` checks the
    cross-references on top."""
    pytest.importorskip("sphinx", reason="the docs extra (sphinx) is not installed")
    import docutils.core
    import docutils.utils
    from docutils.parsers.rst import Directive, directives, roles
    from sphinx.ext.napoleon import Config
    from sphinx.ext.napoleon.docstring import NumpyDocstring

    spec = importlib.util.spec_from_file_location("docs_conf", DOCS / "conf.py")
    conf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conf)
    for role in ("func", "class", "meth", "attr", "mod", "data", "obj", "exc", "doc", "ref"):
        roles.register_generic_role(role, docutils.nodes.literal)

    class SphinxDirective(Directive):
        """Stand-in for a Sphinx directive napoleon emits (``.. attribute::`` ...): its content
        is parsed as reStructuredText, so the markup inside is checked too."""

        has_content, optional_arguments, final_argument_whitespace = True, 1, True
        option_spec = {"type": directives.unchanged, "value": directives.unchanged,
                       "no-index": directives.flag}

        def run(self):
            node = docutils.nodes.container()
            self.state.nested_parse(self.content, self.content_offset, node)
            return [node]

    for name in ("attribute", "method", "seealso", "versionadded", "versionchanged", "py:type"):
        directives.register_directive(name, SphinxDirective)
    config = Config(napoleon_use_param=False, napoleon_use_rtype=False)
    problems = []
    for modname in API_MODULES:
        for name, doc in _docstrings(importlib.import_module(modname)):
            lines = doc.splitlines()
            conf._process_docstring(None, "", name, None, {}, lines)
            text = "\n".join(NumpyDocstring(lines, config).lines())
            doctree = docutils.core.publish_doctree(text, settings_overrides={
                "report_level": 5, "halt_level": 5, "warning_stream": False})
            messages = [m for m in doctree.traverse(docutils.nodes.system_message)
                        if m["level"] >= docutils.utils.Reporter.WARNING_LEVEL]
            problems += [f"{name}: {m.astext()[:160]}" for m in messages]
    assert not problems, "\n".join(problems)
