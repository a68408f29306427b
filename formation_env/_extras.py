"""Imports of optional dependencies with an error that names the extra to install."""

from __future__ import annotations

import importlib


def require(module: str, extra: str, purpose: str):
    """Import ``module`` or raise ImportError saying ``pip install 'formation-env[extra]'``."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(f"{purpose} needs {module.split('.')[0]}: "
                          f"pip install 'formation-env[{extra}]'") from exc
