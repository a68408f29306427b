"""The compiled (numba) path: the closed-loop integrator, the observation pass, the control period
as one call, and the copy of it specialised to a task's structure.

- :mod:`~formation_env.compiled.jit`: numba's decorators and atomics, ``available()``;
- :mod:`~formation_env.compiled.threads`: the thread pool, chunks claimed from an atomic
  counter;
- :mod:`~formation_env.compiled.rows`, :mod:`~formation_env.compiled.lanes`: the integrator in
  the batch's layout and on chunks of ``LANES`` episodes (the same numbers bit for bit);
- :mod:`~formation_env.compiled.loop`: ``CompiledLoop`` (the packed plant and controller) and
  ``integrate``, which picks a layout;
- :mod:`~formation_env.compiled.observe`: ``observe_batch``, ``Observer``;
- :mod:`~formation_env.compiled.reduce`: numpy's reductions with numpy's bits;
- :mod:`~formation_env.compiled.period`: ``control_period``, ``rollout_periods`` and their
  constant arguments, ``PeriodPlan``;
- :mod:`~formation_env.compiled.dispatch`: ``CompiledPeriod``, a task's period;
- :mod:`~formation_env.compiled.specialise`: the period specialised to a task's structure.

The package re-exports the public names of these modules. Nothing here imports
:mod:`formation_env.envs`.
"""

from .dispatch import CLAIM_CHUNK, CompiledPeriod
from .jit import available
from .lanes import LANES, integrate_lanes
from .loop import (
    DAMPING_CODE,
    LANES_MAX_AGENTS,
    LANES_MIN_BATCH,
    METHOD_CODE,
    CompiledLoop,
    integrate,
    use_compiled,
)
from .observe import Observer, observe_batch
from .period import (
    PeriodPlan,
    control_period,
    control_period_claimed,
    rollout_periods,
    rollout_periods_claimed,
)
from .reduce import PAIRWISE_BLOCK, block_sum, mean_rows, row_max_abs, row_mean, unpack_columns
from .rows import integrate_rows
from .threads import (
    PARALLEL_MIN_BATCH,
    STEP_PARALLEL_MIN_BATCH,
    THREADS_VAR,
    claim,
    n_threads,
    run_batched,
    run_claimed,
    run_split,
)

__all__ = [
    "CLAIM_CHUNK",
    "DAMPING_CODE",
    "LANES",
    "LANES_MAX_AGENTS",
    "LANES_MIN_BATCH",
    "METHOD_CODE",
    "PAIRWISE_BLOCK",
    "PARALLEL_MIN_BATCH",
    "STEP_PARALLEL_MIN_BATCH",
    "THREADS_VAR",
    "CompiledLoop",
    "CompiledPeriod",
    "Observer",
    "PeriodPlan",
    "available",
    "block_sum",
    "claim",
    "control_period",
    "control_period_claimed",
    "integrate",
    "integrate_lanes",
    "integrate_rows",
    "mean_rows",
    "n_threads",
    "observe_batch",
    "rollout_periods",
    "rollout_periods_claimed",
    "row_max_abs",
    "row_mean",
    "run_batched",
    "run_claimed",
    "run_split",
    "unpack_columns",
    "use_compiled",
]
