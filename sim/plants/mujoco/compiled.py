"""The switch of the compiled (numba) kernels of the MuJoCo closed loop's hot paths.

``drive_kernel.py`` (the drive tick and the heading sensors' arithmetic) and ``sim/sensors/lidar_kernel.py``
(the lidar's circle fits) give the numpy paths' bits at a fraction of their per-call cost
(``tests/test_compiled_kernels.py``): they take about 0.2 of the physics time off the paper10_mujoco loop
(``bench/README.md``). The price is numba's memory: importing it and loading the kernels add about 140 MB
to the peak RSS of a ``cdcl run`` (paper10_mujoco: 502 against 360 MB with its outputs). With
``ENABLED = False`` (set before the plant and the lidar are built) every path is numpy and numba is not
imported by them.
"""

from __future__ import annotations

ENABLED = True
