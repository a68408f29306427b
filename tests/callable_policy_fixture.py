"""Policies for the ``module:function`` specs of ``formation-env evaluate`` (tests only).

``tests/`` is on ``sys.path`` under pytest, so ``--policies callable_policy_fixture:<name>``
imports this module.
"""

from __future__ import annotations

import numpy as np


class ZeroActions:
    """A policy object: ``act(observations) -> actions``, every action 0."""

    def __init__(self, env):
        self.shapes = {a: env.action_space(a).shape for a in env.possible_agents}

    def act(self, observations: dict) -> dict:
        return {a: np.zeros(self.shapes[a], np.float32) for a in observations}


def zero_residual(env):
    """Zero residual: exactly the embedded adaptive controller."""
    return ZeroActions(env)


zero_residual.interface = {"action_mode": "residual"}


def zero_function():
    """A factory without arguments that returns a plain callable: no force at all."""

    def act(observations):
        return {a: np.zeros(2 if a.startswith("planar") else 3) for a in observations}

    return act


def saturating(env):
    """Actions far outside [-1, 1] (clipped by the harness as by the envs)."""
    return lambda obs: {a: np.full(env.action_space(a).shape, 50.0) for a in obs}


def wrong_shape(env):
    return lambda obs: {a: np.zeros(7) for a in obs}


def missing_agent(env):
    return lambda obs: {a: np.zeros(env.action_space(a).shape) for a in list(obs)[1:]}


def non_finite(env):
    return lambda obs: {a: np.full(env.action_space(a).shape, np.nan) for a in obs}


def not_a_policy(env):
    return 42


def factory_raises(env):
    raise RuntimeError("no checkpoint here")


def act_raises(env):
    def act(obs):
        raise KeyError("agent_7")

    return act


def bad_interface(env):
    return ZeroActions(env)


bad_interface.interface = {"u_sat": 10.0}


NOT_CALLABLE = 3
