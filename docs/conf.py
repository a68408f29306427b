"""Sphinx configuration of the formation_env documentation (``make docs``).

Sphinx with furo and myst-parser (Markdown pages, like Gymnasium's and PettingZoo's sites);
napoleon reads the numpydoc sections of the docstrings. The build is strict: ``make docs`` runs
``sphinx-build -W --keep-going -n``, so a broken link, reference or docstring cross-reference
fails it. The task pages and their GIFs are generated from the task registry at every build
(``docs/_scripts/gen_tasks.py``).
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(DOCS / "_scripts"))
sys.path.insert(0, str(ROOT))

from sphinx.ext.napoleon.docstring import NumpyDocstring  # noqa: E402

import formation_env  # noqa: E402

project = "formation_env"
author = "formation_env contributors"
release = version = formation_env.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "_scripts", "_templates", "README.md"]
templates_path = ["_templates"]

html_theme = "furo"
html_title = f"formation_env {release}"
html_static_path = ["_static"]

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

autosummary_generate = True
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
napoleon_numpy_docstring = True
napoleon_google_docstring = False
napoleon_use_rtype = False
# parameter types stay text ("array (..., N, 3)", "float, m"), not cross-references
napoleon_use_param = False
autodoc_inherit_docstrings = False  # gymnasium's own docstrings are gymnasium's to document

# Strict cross-references. No network at build time, so no intersphinx: the references to
# third-party types that the docstrings and annotations make are not resolvable here and are
# listed below (each a library the package builds on).
nitpicky = True
nitpick_ignore_regex = [
    (r"py:.*", r"(numpy|np|gymnasium|gym|pettingzoo|torch|stable_baselines3|numba|scipy|"
               r"matplotlib|ray|torchrl|tensordict|supersuit)(\..*)?"),
    (r"py:.*", r"(NDArray|ArrayLike|DTypeLike|Box|Dict|Space|Env|VectorEnv|ParallelEnv|AECEnv|"
               r"VecEnv|MappingProxyType|Path|Callable|Sequence|Mapping|Iterable|Iterator|Any|"
               # third-party names in annotations imported for type checking only
               r"AutoresetMode|OrderEnforcingWrapper|VecEnvIndices|VecEnvObs|VecEnvStepReturn)"),
    # the standard library (no intersphinx inventory offline)
    (r"py:.*", r"(pathlib|collections|types|typing|os|dataclasses|enum|concurrent|threading|"
               r"argparse|io)\..*"),
    # private type aliases of gymnasium's Box.__init__ signature, shown for LazySeedBox
    (r"py:class", r"_To(Seed|Shape)"),
]


def _md_tables_to_rst(lines: list[str]) -> list[str]:
    """Markdown-flavoured docstring sections (``## Title`` and pipe tables, as in the env
    docstrings, which the task pages read as Markdown) as reStructuredText for autodoc."""
    out, i = [], 0
    while i < len(lines):
        line = lines[i]
        m = re.match(r"^(\s*)## (.+)$", line)
        if m:
            out += [f"{m.group(1)}.. rubric:: {m.group(2)}", ""]
            i += 1
            continue
        if (line.lstrip().startswith("|") and i + 1 < len(lines)
                and re.match(r"^\s*\|[-:| ]+\|\s*$", lines[i + 1])):
            indent = line[: len(line) - len(line.lstrip())]
            rows = []
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                if not re.match(r"^\s*\|[-:| ]+\|\s*$", lines[i]):
                    cells = re.split(r"(?<!\\)\|", lines[i].strip())[1:-1]
                    rows.append([c.strip() for c in cells])
                i += 1
            out += [f"{indent}.. list-table::", f"{indent}   :header-rows: 1", ""]
            for row in rows:
                for k, cell in enumerate(row):
                    out.append(f"{indent}   {'* -' if k == 0 else '  -'} {cell}")
            out.append("")
            continue
        out.append(line)
        i += 1
    return out


_ABS = re.compile(r"(?<![\\|`\w])\|(\w[\w()]*)\|(?![`\w])")  # |x|: an absolute value
_CODE = re.compile(r"(``.*?``|`[^`]*`)")


def _absolute_values(line: str) -> str:
    """``|entry|`` in running text is an absolute value, not a substitution reference (and an
    escaped ``\\|`` inside a code span is a plain ``|`` there)."""
    parts = _CODE.split(line)
    return "".join(p.replace("\\|", "|") if k % 2 else _ABS.sub(r"\\|\1\\|", p)
                   for k, p in enumerate(parts))


def _process_docstring(app, what, name, obj, options, lines):
    if any(re.match(r"^\s*(## |\|)", ln) for ln in lines):
        lines[:] = _md_tables_to_rst(lines)
    lines[:] = [_absolute_values(ln) for ln in lines]



def _canonical(target: str) -> str | None:
    """Where a re-exported object of the package is documented: ``formation_env.parallel_env``
    -> ``formation_env.envs.parallel.parallel_env`` (classes and functions by their
    ``__module__``; data by the module, among those loaded, that holds it under its name);
    None if ``target`` names nothing or is already that name."""
    parts = target.split(".")
    for i in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for name in parts[i:]:
                obj = getattr(obj, name)
        except AttributeError:
            return None
        module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
        if isinstance(obj, type) or callable(obj) and module and qualname:
            found = f"{module}.{qualname}"
        else:  # data: the deepest loaded module of the package that holds it
            assigned = re.compile(rf"^{re.escape(parts[-1])}\b[^=\n]*=", re.M)
            holders = [m for m, mod in list(sys.modules.items())
                       if m.startswith("formation_env") and getattr(mod, parts[-1], None) is obj
                       and getattr(mod, "__file__", None)
                       and assigned.search(Path(mod.__file__).read_text())]
            found = f"{holders[0]}.{parts[-1]}" if holders else None
        return found if found != target else None
    return None


_WORDS = re.compile(r"^([a-z]\w*|[A-Z]|\d+)$")  # "mapping", "optional", "N", "3": type text


def _resolve(app, env, node, contnode):
    """Resolve a Python cross-reference to a name the package re-exports, or a relative one, at
    the object's definition; a parameter or attribute type written in words or as a shape
    (``(T, N, 3) array``, ``mapping``) is text, not a reference, and is left as it is."""
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    if node.get("reftype") in ("class", "obj") and (_WORDS.match(target) or " " in target):
        return contnode
    candidates = [target]
    module = node.get("py:module")
    if module and not target.startswith("formation_env"):
        parts = module.split(".")
        candidates = [".".join(parts[:i] + [target]) for i in range(len(parts), 0, -1)]
    domain = env.get_domain("py")
    for cand in candidates:
        for name in filter(None, (cand, _canonical(cand))):
            ref = node.deepcopy()
            ref["reftarget"], ref["refspecific"] = name, False
            found = domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], name,
                                        ref, contnode)
            if found is not None:
                return found
    return None


def _no_inline_type(self):
    """Napoleon reads the first line of a data or attribute docstring as ``type: text`` when it
    holds a colon (``"m: the largest distance ..."``); the package's types are annotations, so
    the whole docstring is text."""
    lines = [self._lines.next(), *self._dedent(self._consume_to_end())]
    return "", self.__class__(lines, self._config).lines()


NumpyDocstring._consume_inline_attribute = _no_inline_type


# the packages that re-export names: their pages list them, the defining modules document them
autosummary_context = {"exports": {
    m: [(n, _canonical(f"{m}.{n}")) for n in importlib.import_module(m).__all__
        if not n.startswith("_")]
    for m in ("formation_env", "formation_env.envs", "formation_env.core",
              "formation_env.evaluation", "formation_env.compiled")}}


def setup(app):
    import gen_tasks

    # before the builder starts: it checks html_static_path, which the GIFs are written into
    app.connect("config-inited", lambda app, config: gen_tasks.generate(DOCS))
    app.connect("missing-reference", _resolve)
    app.connect("autodoc-process-docstring", _process_docstring)
