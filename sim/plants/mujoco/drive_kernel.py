"""One tick of :class:`sim.plants.mujoco.drive.DiffDriveDrive`, and the heading sensors' arithmetic, compiled.

The drive loop runs five ticks per control step (50 per simulated second); in numpy a tick is some fifty
calls on (N, 2) arrays, about 1 µs each whatever N is, which made the drive loop a tenth of the MuJoCo
closed loop's time (``bench/bench_mujoco_episode.py``). :func:`tick` is the same arithmetic, element by
element and in the same order (``DiffDriveDrive._tick_numpy``, kept as the reference and as the path of a
tick at the wheel speed limit), so the results are the same bits: numba compiles ``+ - * /`` to the IEEE
operations numpy performs (no fast-math, no fused multiply-add) and the cosines and sines of the headings
are numpy's, passed in (``DiffDriveDrive(compiled=False)`` ticks in numpy; ``tests/test_golden.py`` pins
the paper10_mujoco run, which ticks through both paths). :func:`physics_tick` wraps it with the reads and
the write around it (the tick's heading, wheel setpoints and speeds from MjData, the controls into it), which
were another dozen calls per tick; its arctan2, cosines and sines are the C library's. The tick's heading is
the robot's belief propagated with its gyro (``DiffDriveDrive.heading_for_tick``'s trapezoid, the same
arithmetic), or in an exact-heading step the heading sensor's yaw from its quaternion.

Compiled on first use and cached next to this file (or in the user's cache folder); where neither can be
written, each process compiles it again (about a second).
"""

from __future__ import annotations

import numpy as np

from estimator.numba_jit import jit_cached as _jit


@_jit
def _maximum(x, y):
    return x if (x >= y or x != x) else y  # np.maximum: NaN if either is NaN


@_jit
def _minimum(x, y):
    return x if (x <= y or x != x) else y  # np.minimum


@_jit
def tick(pdot, a, c, s, setpoints, wheel_speeds_now, band, rw, half_track, half_rw, track, b, h, max_speed,
         accel, torque, torque_ticks):  # fmt: skip
    """One drive tick in place (``DiffDriveDrive._tick_numpy``'s arithmetic).

    ``pdot`` (N, 2) the desired point velocities, updated; ``a`` (N, 2) commanded accelerations; ``c``,
    ``s`` (N,) cosines and sines of the headings; ``setpoints``, ``wheel_speeds_now`` (N, 2); ``band`` (N, 2)
    the torque bands; the geometry's constants as ``DiffDriveDrive`` evaluates them; ``accel`` (N, 2) and
    ``torque`` (N,) bool are written, ``torque_ticks`` (N,) incremented where the torque limit cut.

    Returns -1, having written nothing, when a target wheel speed is beyond ``max_speed`` (or NaN is
    involved): the numpy path then takes the tick. Otherwise the number of robots the torque limit cut.
    """
    n = pdot.shape[0]
    for i in range(n):  # the speed limit first: nothing is written when the numpy path has to run
        v = pdot[i, 0] * c[i] + pdot[i, 1] * s[i]
        side = pdot[i, 1] * c[i] - pdot[i, 0] * s[i]
        base = v / rw
        half = half_track * (side / b)
        left, right = base + half * -1.0, base + half * 1.0
        if not (abs(left) <= max_speed and abs(right) <= max_speed):
            return -1
    cut = 0
    for i in range(n):
        ci, si = c[i], s[i]
        v = pdot[i, 0] * ci + pdot[i, 1] * si
        side = pdot[i, 1] * ci - pdot[i, 0] * si
        base = v / rw
        half = half_track * (side / b)
        target_l, target_r = base + half * -1.0, base + half * 1.0
        reach_l = _minimum(_maximum(target_l, wheel_speeds_now[i, 0] - band[i, 0]), wheel_speeds_now[i, 0] + band[i, 0])
        reach_r = _minimum(_maximum(target_r, wheel_speeds_now[i, 1] - band[i, 1]), wheel_speeds_now[i, 1] + band[i, 1])
        cut_i = reach_l != target_l or reach_r != target_r
        torque[i] = cut_i
        v = half_rw * (reach_l + reach_r)
        omega = rw * (reach_r - reach_l) / track
        if cut_i:  # anti-windup: lookahead_velocity(heading, v, omega, b)
            cut += 1
            torque_ticks[i] += 1
            side = b * omega
            pdot[i, 0] = v * ci - side * si
            pdot[i, 1] = v * si + side * ci
        along = a[i, 0] * ci + a[i, 1] * si
        across = a[i, 1] * ci - a[i, 0] * si
        v_dot = along + b * omega * omega
        omega_dot = (across - v * omega) / b
        base = v_dot / rw
        half = half_track * omega_dot
        accel[i, 0] = (base + half * -1.0) + (reach_l - setpoints[i, 0]) / h
        accel[i, 1] = (base + half * 1.0) + (reach_r - setpoints[i, 1]) / h
        pdot[i, 0] = pdot[i, 0] + h * a[i, 0]
        pdot[i, 1] = pdot[i, 1] + h * a[i, 1]
    return cut


@_jit
def heading_arguments(sensordata, left, right, y, x):
    """The arguments of ``Physics.headings``' arctan2 from the heading sensors' quaternions, in place:
    ``y = 2 (w z + x y)``, ``x = 1 - 2 (y y + z z)`` with ``left`` (4, N) the sensordata columns of
    (w, x, y, z) and ``right`` those of (z, y, y, z): numpy's products and sums, in its order."""
    for i in range(y.size):
        wz = sensordata[left[0, i]] * sensordata[right[0, i]]
        xy = sensordata[left[1, i]] * sensordata[right[1, i]]
        yy = sensordata[left[2, i]] * sensordata[right[2, i]]
        zz = sensordata[left[3, i]] * sensordata[right[3, i]]
        y[i] = 2.0 * (wz + xy)
        x[i] = 1.0 - 2.0 * (yy + zz)


@_jit
def physics_tick(sensordata, left, right, gyro_col, mode, belief, yaw_prev, half_h, act, setpoint_col, speed_col,
                 ctrl, ctrl_col, pdot, a, band, rw, half_track, half_rw, track, b, h, max_speed, c, s, setpoints,
                 speeds, accel, torque, torque_ticks):  # fmt: skip
    """One drive tick read from and written to the physics' arrays: what ``MujocoPlant.step`` does per tick
    with ``DiffDriveDrive.heading_for_tick``, ``Physics.wheel_setpoints``, ``wheel_speeds``, :func:`tick` and
    ``set_controls``.

    ``sensordata``, ``act`` and ``ctrl`` are MjData's arrays; ``setpoint_col``, ``speed_col`` and ``ctrl_col``
    (N, 2) the activation, sensordata and actuator columns of each robot's (left, right) wheel. The tick's
    heading, by ``mode`` (``drive.HEADING_EXACT``, ``HEADING_BELIEF``, ``HEADING_PROPAGATE``):

    - 0, exact: the heading sensor's yaw, ``arctan2`` of the quaternion arguments (``left``, ``right`` (4, N)
      as in :func:`heading_arguments`); ``belief``, ``yaw_prev`` are not read;
    - 1, belief: ``belief`` (N,) as it is;
    - 2, propagate: ``belief += half_h * (yaw_prev + ω)``, ``yaw_prev = ω``, in place, with ``ω`` the gyros'
      yaw rates (sensordata columns ``gyro_col`` (N,)).

    The heading, its cosine and its sine are the C library's: numpy's where numpy does not bring its own SIMD
    versions, which ``DiffDriveDrive.tick_physics`` checks before it calls this (``compiled.numpy_math_is_libm``).
    ``c``, ``s`` (N,) and ``setpoints``, ``speeds`` (N, 2) are scratch; the rest as :func:`tick`.

    Returns :func:`tick`'s value; at -1 (the wheel speed limit) nothing but scratch and the propagation of
    mode 2 has been written, so the numpy path can take the tick.
    """
    n = pdot.shape[0]
    if mode == 0:
        heading_arguments(sensordata, left, right, s, c)
    for i in range(n):
        if mode == 0:
            heading = np.arctan2(s[i], c[i])
        else:
            if mode == 2:
                w = sensordata[gyro_col[i]]
                belief[i] = belief[i] + half_h * (yaw_prev[i] + w)
                yaw_prev[i] = w
            heading = belief[i]
        c[i] = np.cos(heading)
        s[i] = np.sin(heading)
        for j in range(2):
            setpoints[i, j] = act[setpoint_col[i, j]]
            speeds[i, j] = sensordata[speed_col[i, j]]
    cut = tick(pdot, a, c, s, setpoints, speeds, band, rw, half_track, half_rw, track, b, h, max_speed, accel,
               torque, torque_ticks)  # fmt: skip
    if cut >= 0:
        for i in range(n):
            for j in range(2):
                ctrl[ctrl_col[i, j]] = accel[i, j]
    return cut
