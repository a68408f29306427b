"""Measurements of the package, not part of its API: the throughput benchmark
(:mod:`formation_env.lab.benchmark`, ``formation-env benchmark``) and the peer simulators it
is measured against (:mod:`formation_env.lab.peers`: MPE2, VMAS, JaxMARL drivers).

Nothing else in the package imports these modules at import time; ``formation-env benchmark``
loads them when it runs. They ship in the wheel so that the command works from an install.
"""
