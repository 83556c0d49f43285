"""The filters of the unicycle motion model (state ``[x, y, θ]`` per robot, driven by wheel odometry).

``ekf``: the central robot-pose EKFs (:class:`~estimator.unicycle.ekf.UnicycleCL`, kinds ``joint``,
``joint_sparse``, ``naive``, ``odometry``), the odometry integration
(:func:`~estimator.unicycle.ekf.odometry_increments`) and the argument checks the unicycle filters share;
``split_ci``: one filter per robot fused by split CI or CI (:class:`~estimator.unicycle.split_ci.SplitCIUnicycle`);
``followers``: the episode loop's adapter of those filters for the MuJoCo diffdrive followers
(:class:`~estimator.unicycle.followers.UnicycleEstimation`). The fusion step both motion models share is
:mod:`estimator.split_ci_common`.
"""
