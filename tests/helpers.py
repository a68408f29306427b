"""Small helpers shared by the test modules (importable: ``tests/`` is on the path)."""

from __future__ import annotations

import numpy as np

from formation_env.cli import main


def canon(x):
    """A hashable, bit-exact image of nested dicts/lists/arrays/floats (for ``==``)."""
    if isinstance(x, dict):
        return tuple(sorted((k, canon(v)) for k, v in x.items()))
    if isinstance(x, list | tuple):
        return tuple(canon(v) for v in x)
    if isinstance(x, np.ndarray | np.generic):
        a = np.asarray(x)
        return ("nd", a.dtype.str, a.shape, a.tobytes())
    if isinstance(x, float):
        return ("f", np.float64(x).tobytes())
    return x


def run_cli(argv, capsys):
    """``formation-env argv`` in process -> (exit code, stdout, stderr); argparse errors give
    their SystemExit code."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err
