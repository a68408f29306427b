"""The argument helpers that the command line and the benchmark harness share (path checks,
bounded repeats), in a module of their own so that neither imports the other."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

BENCH_MAX_REPEATS = 100
"""Most timed repeats of ``formation-env benchmark`` (each size's repeats take seconds)."""


def bench_repeats(text: str) -> int:
    """argparse type of ``benchmark --repeats``: an integer in [1, :data:`BENCH_MAX_REPEATS`]."""
    try:
        x = int(text)
    except ValueError:
        x = None
    if x is None or not 1 <= x <= BENCH_MAX_REPEATS:
        raise argparse.ArgumentTypeError(f"must be an integer in [1, {BENCH_MAX_REPEATS}], "
                                         f"got {text!r}")
    return x


def path_arg(text: str) -> Path:
    """argparse type: a non-empty path."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must be a non-empty path, got {text!r}")
    return Path(text)


def unwritable(path: Path, directory: bool = False) -> str | None:
    """Why ``path`` cannot be written (a file, or a directory to create), or None if it can.

    Nothing is created: an existing path must be a writable file (directory), a missing one needs
    its nearest existing ancestor to be a writable directory.
    """
    try:
        if path.exists():
            if directory and not path.is_dir():
                return f"{path} exists and is not a directory"
            if not directory and path.is_dir():
                return f"{path} is a directory, not a file"
            if not os.access(path, os.W_OK | (os.X_OK if directory else 0)):
                return f"{path} is not writable"
            return None
        parent = path.absolute().parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            return f"cannot create {path}: {parent} is not a directory"
        if not os.access(parent, os.W_OK | os.X_OK):
            return f"cannot create {path}: directory {parent} is not writable"
    except OSError as exc:
        return f"cannot write {path}: {exc.strerror or exc}"
    return None
