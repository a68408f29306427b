"""Throughput of formation_env side by side with MPE2, VMAS and JaxMARL (medians of repeats).

    python benchmarks/throughput.py [--quick] [--no-peers] [--json out.json]

Peers are optional (``pip install -e ".[peers]"``, with a CPU torch first); a missing peer is
reported and skipped. Same as ``formation-env benchmark``.
"""

from formation_env.lab.benchmark import main

if __name__ == "__main__":
    raise SystemExit(main())
