"""The filters of the double-integrator motion model (the paper's: state ``[x, y, vx, vy]`` per follower,
driven by the commanded accelerations).

``ekf``: the central cooperative-localization EKFs (:class:`~estimator.double_integrator.ekf.CooperativeEKF`,
kinds ``joint``, ``joint_sparse``, ``naive``); ``split_ci``: one filter per follower fused by split CI or CI
(:class:`~estimator.double_integrator.split_ci.SplitCIFollowers`, kinds ``decentralized``, ``ci``), with
broadcast copies predicted by their age; ``split_ci_kernel``: its compiled fusion round. The fusion step both
motion models share is :mod:`estimator.split_ci_common`.
"""
