"""The compiled control period specialised to one task's structure, for large batches.

:func:`~formation_env.compiled.lanes.integrate_lanes` serves every task: the controller's law,
the regressors, the frames, saturation, the actuator lag and the integrator are arguments, so
inside its vectorised episode loops each of them is a select (both sides computed), and the
springs run over edge indices known only at run time. For one task they are all fixed. This
module writes a copy of the kernel with them fixed, by a structural transformation of the
generic kernel (so the arithmetic is the same, operation for operation, and the numbers the same
bit for bit). The kernel is read as the syntax tree of its Python source (``ast``) and
changed at nodes found by their structure, never by their text (formatting, comments and
docstrings do not count: ``tests/test_specialise_format.py`` generates the modules from a
``ruff format``-ed copy of the package and compares the trees):

- the flags become constants, assigned first thing (LLVM then drops the branches not taken),
  and the assignment of ``lagged`` a constant;
- the agent loop (the ``for a in range(n)`` whose body starts ``pl = planar[a]``) is split into
  runs of planar and free agents (agents in index order, so every sum over agents keeps its
  order), each a copy of the loop with its planarity a constant;
- for formations of at most :data:`MAX_AGENTS` agents, the springs (the stage's ``if on:``
  block) are written out edge by edge in one loop over the episodes (``_edges_source``, a
  template of this module), positions and gradients held in registers (each agent's gradient
  summed in edge order, as the generic kernel sums it), and the agent loop's zeroing of the
  gradient rows is dropped.

A node the transformation needs and does not find exactly once raises :class:`GenerationError`
naming it (the task then keeps the generic kernels, with one warning).

For formations of at most :data:`MAX_AGENTS` agents the observation pass that follows the
integration (:func:`~formation_env.compiled.observe.observe_batch`) is written out too
(:func:`observe_source`): every layout column and index a literal, one episode straight-line
code. That pass is this module's own template (``_observe_blocks``), not derived from the
generic pass's source: the tests hold its numbers to the generic pass's bit for bit, and name it
when the generic pass's syntax tree changes (``tests/test_specialise.py``). The control period
is then fused (:func:`period_lanes_source`, :func:`period_source`, transformations of the
syntax trees of the specialised ``integrate_lanes`` and of
:func:`~formation_env.compiled.period.control_period`): each episode is observed from the
integrator's lanes at the end of its chunk (the pass split into loops over the chunk's episodes
that LLVM vectorises, its branches selects), and its new state written back only when it is
finite, so the period needs neither copies of the state nor a put-back. A task without sensor
noise adds 0.0 there instead of reading its zero noise arrays (``Structure.noiseless``).
What the fusion reads from the period is named by the plan's fields
(:class:`~formation_env.compiled.period.PeriodPlan`, :func:`structure`), not by position.

The copy, with :func:`~formation_env.compiled.loop.integrate`,
:func:`~formation_env.compiled.period.control_period` and
:func:`~formation_env.compiled.period.rollout_periods` calling it, is unparsed from the trees
(:func:`module_source`), written as a module into :func:`cache_dir` and compiled by numba with
its disk cache, like the package's own kernels: the first use of a structure compiles it (25 to
40 s measured on a 2-vCPU machine), later processes load it. The file name is a hash of the
generated source and of the sources it depends on, so an edit of the kernels gives a new module.
``FORMATION_ENV_SPECIALISE=0`` turns the specialised path off.
"""

from __future__ import annotations

import ast
import copy
import hashlib
import importlib
import importlib.util
import inspect
import os
import re
import sys
import textwrap
import threading
from pathlib import Path
from typing import NamedTuple

from .lanes import integrate_lanes
from .loop import integrate
from .period import control_period, control_period_claimed, rollout_periods, rollout_periods_claimed

# the package's modules whose names the generated module sees (its callees and constants)
_NAMESPACE = ("jit", "rows", "lanes", "loop", "observe", "reduce", "threads", "period")

MAX_AGENTS = 8
"""Formations of up to this many agents get the springs written out edge by edge (3 positions
and 3 gradient components per agent live in registers); larger ones keep the generic loop."""

MAX_RUNS = 4
"""The agent loop is split into at most this many runs of planar and free agents (each a copy of
its body); a formation whose kinds alternate more often keeps one loop."""

MIN_BATCH = 256
"""Batches of at least this many episodes use the specialised kernel (below, the generic
kernel's cost is mostly per call, and a compilation would not pay)."""

ENV_VAR = "FORMATION_ENV_SPECIALISE"
CACHE_VAR = "FORMATION_ENV_CACHE"

_LOCK = threading.Lock()
_LOADED: dict[str, object] = {}  # by the hash of the generated source


_ON, _OFF = ("1", "true", "yes", "on"), ("0", "false", "no", "off")
_warned: set[str] = set()


def enabled() -> bool:
    """``FORMATION_ENV_SPECIALISE``: unset or ``1``/``true``/``yes``/``on`` (any case): True;
    ``0``/``false``/``no``/``off``: False. Another value is ignored with one warning naming the
    variable (the default, True, holds). Read at every call."""
    raw = os.environ.get(ENV_VAR)
    if raw is None:
        return True
    v = raw.strip().lower()
    if v in _OFF:
        return False
    if v not in _ON and raw not in _warned:
        import warnings

        _warned.add(raw)
        warnings.warn(f"{ENV_VAR} must be one of {', '.join(_ON + _OFF)}, got {raw!r}; "
                      "specialised kernels stay on", RuntimeWarning, stacklevel=2)
    return True


def cache_dir() -> Path:
    """Where the generated modules go: ``FORMATION_ENV_CACHE``, else
    ``$XDG_CACHE_HOME/formation_env`` (``~/.cache/formation_env``)."""
    root = os.environ.get(CACHE_VAR)
    if root:
        return Path(root).absolute()
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "formation_env"


class ObsStructure(NamedTuple):
    """What a specialised observation pass fixes: the layout's columns and index arrays (the
    packed constants of :class:`~formation_env.compiled.observe.Observer`; gains, lengths and
    gravity stay arguments)."""

    planar: tuple[bool, ...]
    n_free: tuple[int, ...]
    v_col: tuple[int, ...]
    pair_i: tuple[int, ...]
    pair_j: tuple[int, ...]
    nbr_col: tuple[int, ...]
    pair_start: tuple[int, ...]
    ei: tuple[int, ...]
    ej: tuple[int, ...]
    ell: int
    adaptive: bool
    pi: tuple[int, ...]  # the collision pairs
    pj: tuple[int, ...]


class Structure(NamedTuple):
    """What a specialised kernel fixes (the numbers, masses, gains, lengths, stay arguments)."""

    planar: tuple[bool, ...]
    ei: tuple[int, ...]  # the formation's edges, in order
    ej: tuple[int, ...]
    ell: int
    kind: int  # CompiledForm codes: the controller's law, its regressor, the plant's damping
    creg: int
    damp: int
    rot: bool
    apply: bool
    lagged: bool
    has_sat: bool
    method: int
    obs: ObsStructure | None = None  # None: the generic observation pass
    # the task never passes sensor noise (its nv, nr are zeros): the fused pass adds 0.0
    noiseless: bool = False


def _ints(x) -> tuple[int, ...]:
    return tuple(int(v) for v in x)


def structure(plan, noiseless: bool = False) -> Structure:
    """The :class:`Structure` of a :class:`~formation_env.compiled.period.PeriodPlan` (read
    by field name; ``obs`` from its observer's fields, when the plan has them). ``noiseless``:
    the caller's sensor noise arrays ``nv, nr`` are always zeros."""
    obs = None
    if plan.o_agent is not None:
        agent, pair = plan.o_agent, plan.o_pair
        obs = ObsStructure(tuple(bool(x) for x in agent[0]), _ints(agent[1]), _ints(agent[2]),
                           _ints(pair[0]), _ints(pair[1]), _ints(pair[2]),
                           _ints(plan.o_pair_start), _ints(plan.o_edge_idx[0]),
                           _ints(plan.o_edge_idx[1]), int(plan.o_ell), bool(plan.adaptive),
                           _ints(plan.coll[0]), _ints(plan.coll[1]))
    return Structure(tuple(bool(x) for x in plan.planar), _ints(plan.edge_idx[0]),
                     _ints(plan.edge_idx[1]), int(plan.ell), int(plan.kind), int(plan.creg),
                     int(plan.damp), bool(plan.rot), bool(plan.apply), bool(plan.inv_tau > 0.0),
                     bool(plan.has_sat), int(plan.method), obs,
                     bool(noiseless) and obs is not None)


# -- structural transformations ---------------------------------------------------------------
# The generic kernels are read as syntax trees (ast) of their Python source, and changed at
# nodes named by their structure (an assignment to ``lagged``, the ``if on:`` of the springs, the
# loop over the agents that starts ``pl = planar[a]``, ...), never by their text: formatting,
# comments and docstrings do not matter. A node the rewrite needs that is missing, or found
# more than once, raises GenerationError naming it.


class GenerationError(RuntimeError):
    """The generic kernel no longer has a node the rewrite expects (once)."""


def _tree(fn) -> ast.FunctionDef:
    """The syntax tree of the numba function ``fn``'s Python source, without its docstring."""
    (node,) = ast.parse(textwrap.dedent(inspect.getsource(fn.py_func))).body
    _strip_docstring(node)
    return node


def _strip_docstring(node) -> None:
    body = node.body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
            and isinstance(body[0].value.value, str):
        node.body = body[1:] or [ast.Pass()]


def _stmts(src: str) -> list[ast.stmt]:
    """The statements of a source template (any indentation)."""
    return ast.parse(textwrap.dedent(src)).body


def _expr(src: str) -> ast.expr:
    return ast.parse(src.strip(), mode="eval").body


def _dump(node) -> str:
    """``ast.dump`` without the load/store contexts (a name read and one assigned compare
    equal)."""
    return re.sub(r"(, )?ctx=(Load|Store|Del)\(\)", "", ast.dump(node))


def _same(node, template: str) -> bool:
    """Whether ``node`` (an expression or a statement without a body) is ``template``, as
    syntax trees."""
    other = _expr(template) if isinstance(node, ast.expr) else _stmts(template)[0]
    return _dump(node) == _dump(other)


def _lane_loop(node, bound: str | None = None) -> bool:
    """Whether ``node`` is ``for l in range(bound)`` (any bound when None)."""
    return (isinstance(node, ast.For) and isinstance(node.target, ast.Name)
            and node.target.id == "l" and isinstance(node.iter, ast.Call)
            and _same(node.iter.func, "range") and len(node.iter.args) == 1
            and (bound is None or _same(node.iter.args[0], bound)))


def _bodies(tree):
    """Every list of statements in ``tree`` (bodies and else branches)."""
    for node in ast.walk(tree):
        for field in ("body", "orelse", "finalbody"):
            stmts = getattr(node, field, None)
            if isinstance(stmts, list) and stmts and isinstance(stmts[0], ast.stmt):
                yield stmts


def _splice(tree, match, make, what: str, count: int = 1) -> None:
    """Replace each statement of ``tree`` for which ``match`` holds by the statements
    ``make(statement)`` returns; :class:`GenerationError` unless there are ``count`` of them."""
    hits = [(stmts, i) for stmts in _bodies(tree) for i, s in enumerate(stmts) if match(s)]
    if len(hits) != count:
        raise GenerationError(f"formation_env.compiled.specialise: the generic kernel changed; "
                              f"{what} found {len(hits)} times, expected {count}")
    for stmts, i in sorted(hits, key=lambda h: -h[1]):  # in one list: from the last back
        stmts[i:i + 1] = make(stmts[i])
    for node in ast.walk(tree):  # a body left empty
        if getattr(node, "body", None) == []:
            node.body = [ast.Pass()]


def _find(tree, match, what: str):
    """The one node of ``tree`` for which ``match`` holds (else :class:`GenerationError`)."""
    hits = [node for node in ast.walk(tree) if match(node)]
    if len(hits) != 1:
        raise GenerationError(f"formation_env.compiled.specialise: the generic kernel changed; "
                              f"{what} found {len(hits)} times, expected once")
    return hits[0]


def _source(node) -> str:
    return ast.unparse(ast.fix_missing_locations(node)) + "\n"


def _runs(planar) -> list[tuple[int, int, bool]]:
    """Maximal runs ``(start, stop, planar)`` of agents of one kind, in index order."""
    out: list[tuple[int, int, bool]] = []
    for a, pl in enumerate(planar):
        if out and out[-1][2] == pl:
            out[-1] = (out[-1][0], a + 1, pl)
        else:
            out.append((a, a + 1, pl))
    return out


def _edges_source(ei, ej, ell: int) -> str:
    """The springs, written out: one loop over the episodes, every agent's position and
    gradient in locals, each gradient summed in edge order (i's + before j's -)."""
    agents = sorted(set(ei) | set(ej))
    pad = "    "
    lines = [f"dd{k} = d[{k}]\nKK{k} = K[{k}]\n" for k in range(len(ei))]
    lines.append("for l in range(nl):\n")
    for a in agents:
        for x in range(3):
            lines.append(f"{pad}q{a}_{x} = W[{a}, {x}, _QS, l]\n{pad}g{a}_{x} = 0.0\n")
    for k, (i, j) in enumerate(zip(ei, ej, strict=True)):
        lines.append(f"{pad}z0 = q{i}_0 - q{j}_0\n{pad}z1 = q{i}_1 - q{j}_1\n"
                     f"{pad}z2 = q{i}_2 - q{j}_2\n{pad}r2 = z0 * z0 + z1 * z1 + z2 * z2\n")
        if ell == 2:
            lines.append(f"{pad}coef = KK{k} * (r2 - dd{k} * dd{k})\n")
        else:
            lines.append(f"{pad}if r2 > 0.0:\n{pad}    r = np.sqrt(r2)\n"
                         f"{pad}    coef = KK{k} * (r**fe - dd{k} ** fe) * r ** (fe - 2.0)\n"
                         f"{pad}else:\n{pad}    coef = 0.0\n")
        for x in range(3):
            lines.append(f"{pad}g{i}_{x} += coef * z{x}\n")
        for x in range(3):
            lines.append(f"{pad}g{j}_{x} -= coef * z{x}\n")
    for a in agents:
        for x in range(3):
            lines.append(f"{pad}W[{a}, {x}, _GRAD, l] = g{a}_{x}\n")
    return "".join(lines)


def _is_agent_loop(node) -> bool:
    """``for a in range(n):`` whose body starts ``pl = planar[a]``: the right-hand side."""
    return (isinstance(node, ast.For) and _same(node.target, "a") and _same(node.iter, "range(n)")
            and bool(node.body) and _same(node.body[0], "pl = planar[a]"))


def _lanes_tree(st: Structure) -> tuple[ast.FunctionDef, int]:
    """``integrate_lanes`` specialised to ``st``, as a syntax tree, and the count of the
    constants' statements it starts with."""
    planar, ei, ej = st.planar, list(st.ei), list(st.ej)
    fn = _tree(integrate_lanes)
    # the flags: constants from the first line on (the arguments keep their names and types).
    # An exponent other than 2 stays an argument: a constant one would let LLVM rewrite
    # r ** -1.0 as 1 / r, which need not round as pow does.
    consts = _stmts(f"kind, creg, damp = {st.kind}, {st.creg}, {st.damp}\n"
                    f"rot, apply, has_sat, method = {st.rot}, {st.apply}, {st.has_sat}, "
                    f"{st.method}\n" + ("ell = 2\n" if st.ell == 2 else ""))
    fn.body[0:0] = consts
    _splice(fn, lambda s: isinstance(s, ast.Assign) and _same(s.targets[0], "lagged"),
            lambda s: _stmts(f"lagged = {st.lagged}"), "the assignment of lagged")
    # the springs (the `if on:` block of the stage loop): written out for small formations,
    # none without a controller
    springs = lambda s: isinstance(s, ast.If) and _same(s.test, "on")  # noqa: E731
    if st.kind == 0 or not ei:
        _splice(fn, springs, lambda s: [], "the springs' `if on:`")
    elif len(planar) <= MAX_AGENTS:
        _splice(fn, springs, lambda s: _stmts(_edges_source(ei, ej, st.ell)),
                "the springs' `if on:`")
        # they overwrite the gradient rows of every agent on an edge (the others stay 0.0 from
        # the chunk's start): the right-hand side's zeroing for the next stage is not needed
        loop = _find(fn, _is_agent_loop, "the agent loop (`pl = planar[a]`)")
        for x in range(3):
            _splice(loop, lambda s, x=x: _same(s, f"W[a, {x}, _GRAD, l] = 0.0"), lambda s: [],
                    f"the agent loop's `W[a, {x}, _GRAD, l] = 0.0`")
    # the agent loop: one copy per run of planar / free agents (up to MAX_RUNS of them; more
    # runs keep the per-agent select)
    runs = _runs(planar)
    if len(runs) <= MAX_RUNS:
        def split(loop):
            out = []
            for a0, a1, pl in runs:
                run = copy.deepcopy(loop)
                run.iter = _expr(f"range({a0}, {a1})")
                run.body[0] = _stmts(f"pl = {pl}")[0]
                out.append(run)
            return out

        _splice(fn, _is_agent_loop, split, "the agent loop (`pl = planar[a]`)")
    return fn, len(consts)


def lanes_source(st: Structure) -> str:
    """The source of ``integrate_lanes`` specialised to ``st``."""
    return _source(_lanes_tree(st)[0])



# -- the observation pass, written out ------------------------------------------------------------

# where the written-out pass reads an episode's values: from the batch's arrays (episode b) or
# from the lanes of integrate_lanes (lane l of the chunk; :func:`_observe_lanes` adds where its
# noise, outputs and sums go); the row version writes the outputs to episode b's rows ({a}: the
# column)
_OUTPUTS = {"obs": "obs[b, {a}]", "err": "err_out[b, {a}]", "stats": "stats[b, {a}]"}
_NOISE = {"nv": "nv[b, {a}, {x}]", "nr": "nr[b, {a}, {x}]"}  # {a}: the agent or the pair
_ROWS = {"q": "q[b, {a}, {x}]", "p": "p[b, {a}, {x}]", "th": "theta[b, {a}, {x}]",
         "c": "c[b, {a}, {x}]", "m": "m[b, {a}]", "cy": "cy[b, {a}]", "sy": "sy[b, {a}]",
         **_OUTPUTS, **_NOISE}
_LANES = {"q": "W[{a}, {x}, _Q, l]", "p": "W[{a}, {x}, _P, l]", "th": "W[{a}, {x}, _T, l]",
          "c": "W[{a}, {x}, _C, l]", "m": "W[{a}, 0, _M, l]", "cy": "W[{a}, 0, _CY, l]",
          "sy": "W[{a}, 0, _SY, l]"}


def _observe_blocks(st: Structure, at: dict, cst, lanes: bool) -> list[list[str]]:
    """One episode of ``observe_batch`` written out, as blocks of lines (unindented; each block
    a unit the lanes version may put in a loop of its own). Values are read and written as
    ``at`` says (a format string of ``a``, ``x`` or a function of them), the constant arrays'
    entries as ``cst(name, *index)`` gives them. With ``lanes``, every data-dependent branch is
    a select of the same value (the largest entry, the NaN flag, the smallest distance), so
    that LLVM can vectorise the loop over the episodes."""
    o, rot = st.obs, st.rot
    n, ne = len(o.planar), len(o.ei)

    def v(name, a, x=0):
        f = at[name]
        return f(a, x) if callable(f) else f.format(a=a, x=x)

    blocks = [["kin = 0.0", "pot = 0.0", "est = 0.0"]]
    for a in range(n):
        out = blocks[-1] if a == 0 else []
        base = o.v_col[a]
        out += [f"vx = {v('p', a, 0)} / {v('m', a)} + {v('nv', a, 0)}",
                f"vy = {v('p', a, 1)} / {v('m', a)} + {v('nv', a, 1)}"]
        out.append("vz = 0.0" if o.planar[a] else
                   f"vz = {v('p', a, 2)} / {v('m', a)} + {v('nv', a, 2)}")
        if rot:
            out += [f"ox = {v('cy', a)} * vx + {v('sy', a)} * vy",
                    f"oy = -{v('sy', a)} * vx + {v('cy', a)} * vy"]
        else:
            out += ["ox = vx", "oy = vy"]
        out += [f"{v('obs', base)} = ox", f"{v('obs', base + 1)} = oy"]
        if o.n_free[a] == 3:
            out.append(f"{v('obs', base + 2)} = vz")
        for k in range(o.pair_start[a], o.pair_start[a + 1]):
            off, i, j = o.nbr_col[k], o.pair_i[k], o.pair_j[k]
            for x, r in enumerate(("rx", "ry", "rz")):
                out.append(f"{r} = {v('q', j, x)} - {v('q', i, x)} + {v('nr', k, x)}")
            if rot:
                out += [f"tx = {v('cy', i)} * rx + {v('sy', i)} * ry",
                        f"ty = -{v('sy', i)} * rx + {v('cy', i)} * ry", "rx = tx", "ry = ty"]
            out += [f"{v('obs', off)} = rx", f"{v('obs', off + 1)} = ry",
                    f"{v('obs', off + 2)} = rz",
                    f"{v('obs', off + 3)} = np.sqrt(rx * rx + ry * ry + rz * rz)"
                    f" - {cst('pair_d', k)}"]
        for x in range(3):
            out += [f"kin += 0.5 * {v('p', a, x)} * {v('p', a, x)} / {v('m', a)}",
                    f"pot += {v('m', a)} * {cst('g', a, x)} * {v('q', a, x)}"]
            if o.adaptive:
                out += [f"dth = {v('th', a, x)} - {v('c', a, x)}",
                        f"est += dth * dth / (2.0 * {cst('gamma', a, x)})"]
        if a > 0:
            blocks.append(out)
    for a in range(n):
        out = ["big = 0.0", "nan_seen = False"] if a == 0 else []
        for x in range(3):
            out += [f"qx = {v('q', a, x)}", f"px = {v('p', a, x)}", f"tx = {v('th', a, x)}"]
            if lanes:
                out += ["nan_seen = nan_seen | (qx != qx) | (px != px) | (tx != tx)",
                        "av = abs(qx)", "aw = abs(px)", "av = aw if aw > av else av",
                        "aw = abs(tx)", "av = aw if aw > av else av",
                        "big = av if av > big else big"]
            else:
                out += ["if qx != qx or px != px or tx != tx:", "    nan_seen = True",
                        "av = max(abs(qx), abs(px), abs(tx))", "if av > big:", "    big = av"]
        blocks.append(out)
    out = (["big = np.nan if nan_seen else big"] if lanes else
           ["if nan_seen:", "    big = np.nan"])
    out += ["hs = 0.0", "sq_err = 0.0"]
    for k in range(ne):
        i, j = o.ei[k], o.ej[k]
        out += [f"z{x} = {v('q', i, x)} - {v('q', j, x)}" for x in range(3)]
        out += ["r = np.sqrt(z0 * z0 + z1 * z1 + z2 * z2)", f"{v('err', k)} = r - {cst('d', k)}",
                f"sq_err += (r - {cst('d', k)}) * (r - {cst('d', k)})"]
        out.append(f"e = z0 * z0 + z1 * z1 + z2 * z2 - {cst('d', k)} * {cst('d', k)}"
                   if o.ell == 2 else f"e = r**{cst('fe')} - {cst('d', k)} ** {cst('fe')}")
        out.append(f"hs += {cst('K', k)} * e * e")
        blocks.append(out)
        out = []
    # the smallest distance: once it is NaN the generic loop stops, so later pairs are skipped
    out += ["dmin = np.inf"]  # (out holds the lines before the edges when there are none)
    for k, (i, j) in enumerate(zip(o.pi, o.pj, strict=True)):
        out += [f"z{x} = {v('q', i, x)} - {v('q', j, x)}" for x in range(3)]
        out.append("r2 = z0 * z0 + z1 * z1 + z2 * z2")
        cond = ("r2 < dmin or r2 != r2" if k == 0 else
                "r2 < dmin or (r2 != r2 and dmin == dmin)")
        if lanes:
            cond = ("(r2 < dmin) | (r2 != r2)" if k == 0 else
                    "(r2 < dmin) | ((r2 != r2) & (dmin == dmin))")
            out.append(f"dmin = r2 if {cond} else dmin")
        else:
            out += [f"if {cond}:", "    dmin = r2"]
        if len(out) >= _LANES_LOOP_LINES // 2:
            blocks.append(out)
            out = []
    ell = "2" if o.ell == 2 else cst("ell")
    vals = ("kin", f"hs / (2.0 * {ell})", "est", "pot", "np.sqrt(dmin)", "big",
            f"-sq_err / {ne}")
    out += [f"{v('stats', i)} = {val}" for i, val in enumerate(vals)]
    blocks.append(out)
    return blocks


def _observe_body(st: Structure, pad: str, at: dict, names: dict) -> str:
    """One episode of ``observe_batch`` written out (episode ``b``), each line indented by
    ``pad``; values read as ``at`` says, the constant arrays under ``names`` (``g``, ``gamma``,
    ``d``, ``K``, ``pair_d``, ``ell``, ``fe``)."""

    def cst(name, *idx):
        return f"{names[name]}[{', '.join(map(str, idx))}]" if idx else names[name]

    blocks = _observe_blocks(st, at, cst, lanes=False)
    return "".join(f"{pad}{line}\n" for block in blocks for line in block)


_LANES_LOOP_LINES = 60
"""The written-out observation pass in the lanes runs as several loops over the episodes of a
chunk, each of about this many lines: LLVM does not vectorise one loop over all of it (a loop
with that many loads and stores of the scratch array is beyond its dependence analysis) and
does vectorise loops of this size."""

# what the lanes pass carries from one of its loops to the next, through scratch rows
_CARRIED = ("kin", "pot", "est", "big", "nan_seen", "hs", "sq_err", "dmin")


def _observe_lanes(st: Structure, pad: str) -> tuple[str, str, int]:
    """The written-out observation pass over the lanes of a chunk (reading the state where
    ``integrate_lanes`` holds it): ``(head, pass, stats0)``. ``head`` (function level) names
    the gains, lengths and gravity once per call and allocates the scratch
    ``V[row, lane]``; ``pass`` (indented by ``pad``) runs at the end of a chunk: the sensor
    noise of its episodes into ``V`` (with ``st.noiseless``, 0.0 is added instead, the value
    the arrays hold), then the written-out pass in loops of about :data:`_LANES_LOOP_LINES`
    lines, every output in a row of ``V`` and the running sums carried between the loops in
    rows of their own, then a loop that stores an episode's outputs in ``obs``, ``err_out`` and
    ``stats`` (the caller appends the write-back of its state to that loop). ``stats0``:
    ``V``'s row of ``stats``' first column. Every loop but the stores runs over all
    :data:`~formation_env.compiled.lanes.LANES` lanes (a constant trip count; the spare lanes of a
    last, partial chunk hold copies of its last episode, see :func:`period_lanes_source`); the
    stores run over the chunk's ``nl`` episodes."""
    o = st.obs
    n, n_pairs, ne = len(o.planar), len(o.pair_i), len(o.ei)
    # V's rows: the chunk's sensor noise (none when noiseless: 0.0 is added), then the outputs
    # and the carried sums (below)
    nr_row = 3 * n
    rows = 0 if st.noiseless else nr_row + 3 * n_pairs
    obs_cols: list[int] = []
    obs_row: dict[int, int] = {}

    def obs_at(col, _x):
        if col not in obs_row:
            obs_row[col] = len(obs_cols)
            obs_cols.append(col)
        return f"V[{{OBS}} + {obs_row[col]}, l]"

    at = {**_LANES, "obs": obs_at, "err": "V[{{ERR}} + {a}, l]",
          "stats": "V[{{STATS}} + {a}, l]",
          "nv": (lambda a, x: "0.0") if st.noiseless else (lambda a, x: f"V[{3 * a + x}, l]"),
          "nr": (lambda k, x: "0.0") if st.noiseless else
                (lambda k, x: f"V[{nr_row + 3 * k + x}, l]")}
    names = {"g": "og", "gamma": "ogamma", "d": "od", "K": "oK", "pair_d": "o_pair_d",
             "ell": "o_ell", "fe": "ofe"}
    hoisted: dict[str, str] = {}

    def cst(name, *idx):
        if not idx:
            return names[name]
        local = f"oc_{name}_{'_'.join(map(str, idx))}"
        hoisted[local] = f"{names[name]}[{', '.join(map(str, idx))}]"
        return local

    blocks = _observe_blocks(st, at, cst, lanes=True)
    obs0 = rows
    err0 = obs0 + len(obs_cols)
    stats0 = err0 + ne
    carry0 = stats0 + 7
    rows = carry0 + len(_CARRIED)

    first = {"OBS": obs0, "ERR": err0, "STATS": stats0}

    def fill(line):  # the rows, as literals
        return re.sub(r"\{(OBS|ERR|STATS)\} \+ (\d+)",
                      lambda mt: str(first[mt[1]] + int(mt[2])), line)

    blocks = [[fill(line) for line in block] for block in blocks]
    # group the blocks into loops
    loops: list[list[str]] = [[]]
    for block in blocks:
        if loops[-1] and len(loops[-1]) + len(block) > _LANES_LOOP_LINES:
            loops.append([])
        loops[-1] += block
    p4 = pad + "    "
    src = []
    if not st.noiseless:
        src.append(f"{pad}for l in range(LANES):\n{p4}b = min(b0 + l, nb - 1)\n"
                   f"{p4}for a in range({n}):\n{p4}    for x in range(3):\n"
                   f"{p4}        V[3 * a + x, l] = nv[b, a, x]\n"
                   f"{p4}for k in range({n_pairs}):\n{p4}    for x in range(3):\n"
                   f"{p4}        V[{nr_row} + 3 * k + x, l] = nr[b, k, x]\n")

    def used(name, lines):
        pat = re.compile(rf"\b{name}\b")
        return any(pat.search(line) for line in lines)

    defined: list[str] = []
    for i, lines in enumerate(loops):
        later = [line for rest in loops[i + 1:] for line in rest]
        body = []
        for name in defined:  # carried in
            if used(name, lines):
                row = carry0 + _CARRIED.index(name)
                body.append(f"{name} = V[{row}, l] != 0.0" if name == "nan_seen" else
                            f"{name} = V[{row}, l]")
        body += lines
        assigned = [name for name in _CARRIED
                    if any(re.match(rf"{name} (\+|-)?= ", line.strip()) for line in lines)]
        defined += [name for name in assigned if name not in defined]
        for name in assigned:  # carried out (a row keeps its value through loops that skip it)
            if used(name, later):
                row = carry0 + _CARRIED.index(name)
                body.append(f"V[{row}, l] = 1.0 if {name} else 0.0" if name == "nan_seen" else
                            f"V[{row}, l] = {name}")
        src.append(f"{pad}for l in range(LANES):\n" + "".join(f"{p4}{line}\n" for line in body))
    head = "".join(f"    {k} = {val}\n" for k, val in hoisted.items())
    head += f"    V = np.empty(({rows}, LANES))\n"
    # the stores (only the columns the pass writes)
    stores = [f"{p4}obs[b, {col}] = V[{obs0 + r}, l]\n" for r, col in enumerate(obs_cols)]
    stores += [f"{p4}err_out[b, {k}] = V[{err0 + k}, l]\n" for k in range(ne)]
    stores += [f"{p4}stats[b, {k}] = V[{stats0 + k}, l]\n" for k in range(7)]
    src.append(f"{pad}for l in range(nl):\n{p4}b = b0 + l\n" + "".join(stores))
    return head, "".join(src), stats0


def observe_source(st: Structure) -> str:
    """``observe_batch`` written out for ``st.obs`` (at most :data:`MAX_AGENTS` agents): the
    generic pass's operations in its order, with every layout column and index a literal, so one
    episode is straight-line code. The frames (``rot``), the estimate term (``adaptive``) and an
    exponent of 2 are constants; the masses, noise, gains, lengths and gravity stay arguments."""
    p4 = " " * 4
    names = {"g": "g", "gamma": "gamma", "d": "d", "K": "K", "pair_d": "pair_d", "ell": "ell",
             "fe": "fe"}
    head = [
        "@_njit\ndef observe_batch(q, p, theta, c, m, cy, sy, nv, nr, obs, err_out, stats,\n"
        "                  rot, agent, agent_vec, pair, pair_d, pair_start, edge_idx, edge_val,"
        " ell,\n                  adaptive, coll):\n",
        f"{p4}g, gamma = agent_vec[0], agent_vec[1]\n",
        f"{p4}d, K = edge_val[0], edge_val[1]\n",
        f"{p4}nb = q.shape[0]\n",
    ]
    if st.obs.ell != 2:
        head.append(f"{p4}fe = float(ell)\n")
    head.append(f"{p4}for b in range(nb):\n")
    return "".join(head) + _observe_body(st, " " * 8, _ROWS, names)


_LANES_PARAMS_EXTRA = ("nv", "nr", "obs", "err_out", "stats", "o_agent_vec", "o_pair_d",
                       "o_edge_val", "o_ell", "state_limit")
"""The arguments ``period_lanes`` takes after those of ``integrate_lanes``."""

_BATCH_ARRAYS = frozenset(("q", "p", "th", "acc", "u_first", "uref_first", "lam_first", "obs",
                           "err_out", "stats"))


def _period_lanes_tree(st: Structure) -> ast.FunctionDef:
    """The syntax tree of :func:`period_lanes_source`."""
    fn, n_consts = _lanes_tree(st)
    fn.name = "period_lanes"
    fn.args.args += [ast.arg(name) for name in _LANES_PARAMS_EXTRA]
    heads = ("og, ogamma = o_agent_vec[0], o_agent_vec[1]\n"
             "od, oK = o_edge_val[0], o_edge_val[1]\n"
             + ("" if st.obs.ell == 2 else "ofe = float(o_ell)\n"))
    head, lanes_pass, stats0 = _observe_lanes(st, "")
    fn.body[n_consts:n_consts] = _stmts(heads + textwrap.dedent(head))
    chunks = _find(fn, lambda s: isinstance(s, ast.For) and _same(s.target, "b0"),
                   "the loop over the chunks (`for b0 in ...`)")
    if fn.body[-1] is not chunks:
        raise GenerationError("period_lanes: a statement after the loop over the chunks")
    write_back = chunks.body[-1]
    if not (isinstance(write_back, ast.If) and _same(write_back.test, "n_steps > 0")):
        raise GenerationError("period_lanes: the chunk loop does not end with the write-back "
                              "`if n_steps > 0:`")
    del chunks.body[-1]
    # every lane of a chunk (see period_lanes_source): the loads repeat the last episode in the
    # spare lanes, the stores of the first stage's forces keep to the chunk's episodes
    stores = _find(fn, lambda s: isinstance(s, ast.If) and _same(s.test, "s == 0 and first"),
                   "the first stage's stores (`if s == 0 and first:`)")
    _every_lane(fn, skip=stores)
    loads = [s for s in chunks.body if _lane_loop(s) and s.body and _same(s.body[0], "b = b0 + l")]
    if len(loads) != 1:
        raise GenerationError(f"period_lanes: {len(loads)} loops loading a chunk's episodes "
                              "(`b = b0 + l`), expected one")
    loads[0].body[0] = _stmts("b = min(b0 + l, nb - 1)")[0]
    # the observation pass, then the stores and the state written back unless it is not
    # finite (else the start's state stays)
    tail = (f"    if n_steps > 0 and V[{stats0 + 5}, l] < state_limit:\n"
            "        for a in range(n):\n            for x in range(3):\n"
            "                q[b, a, x] = W[a, x, _Q, l]\n                p[b, a, x] = W[a, x, _P, l]\n"
            "                th[b, a, x] = W[a, x, _T, l]\n"
            "        for x in range(3):\n            acc[b, x] = W[0, x, _ACC, l]\n")
    chunks.body += _stmts(lanes_pass + tail)
    _check_lane_stores(fn)
    return fn


def _every_lane(fn, skip) -> None:
    """Every ``for l in range(nl)`` of ``fn`` outside ``skip`` runs over all ``LANES`` lanes,
    and every call ending ``(..., n, nl)`` (rk5's stage helpers) takes ``LANES``."""
    def visit(node):
        for child in ast.iter_child_nodes(node):
            if child is skip:
                continue
            if _lane_loop(child, "nl"):
                child.iter.args[0] = _expr("LANES")
            if isinstance(child, ast.Call) and any(_same(a, "nl") for a in child.args):
                if len(child.args) < 2 or not _same(child.args[-2], "n") \
                        or not _same(child.args[-1], "nl"):
                    raise GenerationError("period_lanes: a helper takes the chunk's count of "
                                          f"episodes: {ast.unparse(child)}")
                child.args[-1] = _expr("LANES")
            visit(child)

    visit(fn)


def period_lanes_source(st: Structure) -> str:
    """``period_lanes``: the specialised ``integrate_lanes`` that also observes each episode from
    its lanes at the end of its chunk (the written-out pass of :func:`observe_source`, reading the
    state where the integrator holds it) and writes an episode's new state back only when it is
    finite by :func:`~formation_env.compiled.period.control_period`'s test (the largest
    \\|entry\\| below ``state_limit``): otherwise the arrays keep the state at the start of the
    period, which is what that function's put-back restores. Its arguments: ``integrate_lanes``'
    and then ``nv, nr, obs, err_out, stats``, the observer's ``agent_vec, pair_d, edge_val, ell``
    and ``state_limit``.

    Its episode loops run over all :data:`~formation_env.compiled.lanes.LANES` lanes of every
    chunk, a trip count LLVM knows, so that a loop needs no remainder and no run-time count
    (0.92x to 1.0x of the period's time at B = 8192 on one core, depending on the task,
    measured). The spare lanes of a last, partial chunk (``nl < LANES`` episodes) are loaded
    with copies of its last episode and computed like the others; only the ``nl`` episodes are
    stored (each lane is computed alone, so the spare ones cannot change another's numbers).
    ``_check_lane_stores`` holds the result to that: a store into a batch array from a loop
    over all lanes (say, one added to ``integrate_lanes`` later) raises
    :class:`GenerationError` instead of writing past the batch."""
    return _source(_period_lanes_tree(st))


def _check_lane_stores(tree):
    """``tree`` (a generated ``period_lanes``, or its source) when every store into a batch
    array (``q[b, ...] = ...``, ``obs[b, ...] = ...``, ...) sits in a loop over the chunk's
    ``nl`` episodes; else :class:`GenerationError` naming the statement (from a loop over all
    ``LANES`` lanes, a spare lane of the last chunk would write past the batch, or over another
    thread's episodes)."""
    if isinstance(tree, str):
        tree = ast.parse(tree)

    def visit(node, bound):
        for child in ast.iter_child_nodes(node):
            inner = bound
            if _lane_loop(child):
                inner = ast.unparse(child.iter.args[0])
            if isinstance(child, (ast.Assign, ast.AugAssign)):
                for t in (child.targets if isinstance(child, ast.Assign) else [child.target]):
                    if (isinstance(t, ast.Subscript) and isinstance(t.value, ast.Name)
                            and t.value.id in _BATCH_ARRAYS and _first_index_is_b(t)
                            and bound != "nl"):
                        raise GenerationError(
                            "period_lanes: a store into a batch array outside a loop over the "
                            f"chunk's nl episodes: {ast.unparse(child)!r}")
            visit(child, inner)

    visit(tree, None)
    return tree


def _first_index_is_b(target: ast.Subscript) -> bool:
    index = target.slice
    first = index.elts[0] if isinstance(index, ast.Tuple) else index
    return _same(first, "b")


_PERIOD_TEST = "not stats[b, 5] < state_limit"
"""The finiteness test of ``control_period`` that ``period_lanes`` repeats (its branch puts a
blown-up episode back): the fusion needs it, as a syntax tree, once."""
_COPIES = ("q", "p", "th", "acc")  # the state control_period copies and puts back


def _period_tree(st: Structure) -> ast.FunctionDef:
    """``control_period`` with its copies of the state, the integration, the observation pass
    and the put-back replaced by one call of ``period_lanes``."""
    fn = _tree(control_period)
    params = ", ".join(a.arg for a in fn.args.args)
    lanes_params = [a.arg for a in _tree(integrate_lanes).args.args]
    put_back = _find(fn, lambda s: isinstance(s, ast.If) and _same(s.test, _PERIOD_TEST),
                     f"control_period's test `if {_PERIOD_TEST}:`")
    for x in _COPIES:
        _splice(fn, lambda s, x=x: _same(s, f"{x}0 = {x}.copy()"), lambda s: [],
                f"control_period's copy `{x}0 = {x}.copy()`")
    call = ", ".join((*lanes_params, *_LANES_PARAMS_EXTRA))
    fused = _stmts("if q.shape[0] < lanes_min:\n"
                   f"    _generic_control_period({params})\n    return\n"
                   f"period_lanes({call})\n")
    _splice(fn, lambda s: isinstance(s, ast.Expr) and isinstance(s.value, ast.Call)
            and _same(s.value.func, "integrate"), lambda s: fused, "control_period's integrate()")
    _splice(fn, lambda s: isinstance(s, ast.Expr) and isinstance(s.value, ast.Call)
            and _same(s.value.func, "observe_batch"), lambda s: [],
            "control_period's observe_batch()")
    # period_lanes kept the start's state of a blown-up episode: no put-back
    for i, x in enumerate(_COPIES):
        _splice(put_back, lambda s, x=x: _same(s, f"{x}[b] = {x}0[b]"),
                lambda s, i=i: [ast.Pass()] if i == 0 else [], f"the put-back of {x}")
    left = sorted({n.id for n in ast.walk(fn) if isinstance(n, ast.Name)
                   and n.id in {f"{x}0" for x in _COPIES}})
    if left:
        raise GenerationError(f"control_period: the copies {left} are read elsewhere")
    return fn


def period_source(st: Structure) -> str:
    """``control_period`` on :func:`period_lanes_source`: the package's function with its copies
    of the state, the integration, the observation pass and the put-back replaced by one call of
    ``period_lanes`` (a batch smaller than ``lanes_min``, which the rows kernel integrates, goes
    to the package's ``control_period``)."""
    return _source(_period_tree(st))


def _imported_sources() -> str:
    """The sources the generated module's compiled code depends on (its callees and the
    constants frozen into it)."""
    from ..core import integrate as reference

    mods = [importlib.import_module(f"{__package__}.{name}") for name in _NAMESPACE]
    return "".join(inspect.getsource(m) for m in (*mods, reference))


def _observe_written_out(st: Structure) -> bool:
    return st.obs is not None and 0 < len(st.obs.ei) and len(st.obs.planar) <= MAX_AGENTS


def module_source(st: Structure) -> str:
    """The whole generated module: the specialised ``integrate_lanes`` (and ``observe_batch``,
    for small formations) and the package's ``integrate``, ``control_period`` and
    ``rollout_periods`` calling them, each function unparsed from its syntax tree (so the
    module does not depend on how the package's source is formatted)."""
    head = (
        '"""Generated by formation_env.compiled.specialise for the structure\n'
        f"{st!r}\n(do not edit: a change of the package's kernels writes a new module).\"\"\"\n"
        "import importlib as _importlib\n\nimport numpy as np\n\n"
        f"for _name in {_NAMESPACE!r}:\n"
        f"    _mod = _importlib.import_module('{__package__}.' + _name)\n"
        "    globals().update({k: v for k, v in vars(_mod).items() if not k.startswith('__')})\n")
    nodes = [_lanes_tree(st)[0], _tree(integrate)]
    if _observe_written_out(st):
        nodes += [*_stmts(observe_source(st)), _period_lanes_tree(st),
                  *_stmts("_generic_control_period = "
                          f"_importlib.import_module('{__package__}.period').control_period"),
                  _period_tree(st)]
    else:
        nodes.append(_tree(control_period))
    nodes += [_tree(control_period_claimed), _tree(rollout_periods),
              _tree(rollout_periods_claimed)]
    return head + "".join("\n\n" + _source(node) for node in nodes)



class CacheError(OSError):
    """A file of the cache directory is corrupt (a truncated or garbled numba index or data file,
    a generated module that is not the one it should be). The file is repaired (removed or
    written again) for the next process; this one keeps the generic kernels."""


def _sound_numba_file(f: Path, data: bytes) -> bool:
    """Whether numba can read its cache file ``f`` (contents ``data``) as it will at the first
    call: an index (``.nbi``) is numba's version, then ``(stamp, overloads)``; a data file
    (``.nbc``) the tuple of a compile result. They are unpickled here as numba unpickles them (the
    package's own cache, not a file given by anyone: see docs/saved_policies.md for those)."""
    import io
    import pickle

    try:
        if f.suffix == ".nbi":
            stream = io.BytesIO(data)
            version = pickle.load(stream)
            import numba

            if version != numba.__version__:  # another numba's: it does not read on
                return True
            stamp, overloads = pickle.loads(stream.read())
            return isinstance(overloads, dict)
        payload = pickle.loads(data)
        from numba.core.compiler import CompileResult

        return isinstance(payload, tuple) and len(payload) == _rebuild_args(CompileResult)
    except Exception:  # truncated, garbled: UnpicklingError, EOFError, ValueError, ...
        return False


def _rebuild_args(cls) -> int:
    """How many items numba's ``CompileResult._rebuild`` takes after the target context (the
    length of a cache data file's tuple)."""
    import inspect

    return len(inspect.signature(cls._rebuild).parameters) - 1


def _numba_cache_files(path: Path) -> list[Path]:
    """numba's index (``.nbi``) and data (``.nbc``) files of the generated module ``path``: in
    its ``__pycache__``, or under ``NUMBA_CACHE_DIR`` when that is set."""
    pattern = f"{path.stem}.*.nb[ic]"
    files = sorted((path.parent / "__pycache__").glob(pattern))
    if os.environ.get("NUMBA_CACHE_DIR"):
        files += sorted(Path(os.environ["NUMBA_CACHE_DIR"]).rglob(pattern))
    return files


def _check_numba_cache(path: Path) -> None:
    """:class:`CacheError` if a numba cache file of the module ``path`` is corrupt (numba would
    fail to read it at the first call: ``UnpicklingError``, ``EOFError``, ``TypeError``); the
    corrupt files are removed first, so that the next process compiles them again."""
    bad = []
    for f in _numba_cache_files(path):
        try:
            data = f.read_bytes()
        except FileNotFoundError:  # removed meanwhile (numba replaces its files)
            continue
        if not _sound_numba_file(f, data):
            bad.append(f)
    if bad:
        for f in bad:
            f.unlink(missing_ok=True)
        raise CacheError(f"corrupt numba cache file {bad[0]} (truncated or garbled"
                         f"{f', and {len(bad) - 1} more' if len(bad) > 1 else ''}); removed, "
                         "the next process compiles it again")


def _write_module(path: Path, src: str) -> None:
    """Write ``src`` to ``path`` atomically (another process may import it meanwhile)."""
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    try:
        tmp.write_bytes(src.encode())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load(st: Structure):
    """The generated module of ``st`` (written and imported on first use, then kept).

    Raises :class:`CacheError` (an OSError: the task keeps the generic kernels, with one
    warning) if the module's file in the cache holds something else than its source (garbled,
    truncated, not UTF-8: it is written again) or one of numba's cache files of it is corrupt
    (it is removed); either way the next process finds a sound cache. The module is compiled
    from its source text (no ``.pyc`` is read)."""
    src = module_source(st)
    digest = hashlib.sha256((src + _imported_sources()).encode()).hexdigest()[:20]
    with _LOCK:
        mod = _LOADED.get(digest)
        if mod is None:
            name = f"formation_env_specialised_{digest}"
            directory = cache_dir()
            directory.mkdir(parents=True, exist_ok=True)
            path = directory / f"{name}.py"
            if not path.exists():
                _write_module(path, src)
            elif path.read_bytes() != src.encode():  # its name is its content's hash
                _write_module(path, src)
                for f in _numba_cache_files(path):  # compiled from what the file held
                    f.unlink(missing_ok=True)
                raise CacheError(f"the generated module {path} did not hold its source "
                                 "(garbled or truncated); written again, the next process "
                                 "compiles it")
            spec = importlib.util.spec_from_file_location(name, path)
            mod = importlib.util.module_from_spec(spec)
            before = sys.modules.get(name)  # the same module from another cache directory
            sys.modules[name] = mod
            try:
                exec(compile(src, str(path), "exec"), mod.__dict__)
                _check_numba_cache(path)  # its data files refer to the module: imported first
            except BaseException:
                if before is None:
                    del sys.modules[name]
                else:
                    sys.modules[name] = before
                raise
            _LOADED[digest] = mod
        return mod
