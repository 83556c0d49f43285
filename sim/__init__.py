"""Simulation side of cdcl: scenarios, plants, sensors, the episode loop, outputs and the CLI."""

import os

# The matrices here are tiny (at most a few dozen rows): a multi-threaded BLAS only adds contention, and
# halves the planner's speed when the other core is busy. Parallelism comes from running episodes in
# separate processes instead. Set before numpy is first imported by the command line; respects a user's
# explicit setting.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
