"""Step throughput of the peer simulators alone (MPE2, VMAS, JaxMARL): a thin script.

    python benchmarks/peers.py [--batch-sizes 1 32] [--peers mpe2 vmas] [--scale 0.1] [--json f]

The code lives in :mod:`formation_env.lab.peers` (same as ``python -m formation_env.lab.peers``);
this file re-exports it. Peers come from the ``peers`` extra; a missing peer is reported and skipped.
"""

from formation_env.lab.peers import *  # noqa: F403  (re-export for `import peers` users)
from formation_env.lab.peers import main

if __name__ == "__main__":
    raise SystemExit(main())
