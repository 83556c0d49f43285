"""Plug-ins written the way a user writes them, outside the package: a filter and a follower control law.

Name them in a scenario (``estimator.kind = "examples.information_filter:make"``, ``[control] follower_law =
"examples.saturated_consensus:make"``) or register them from Python (``sim.register_estimator``,
``sim.register_control``); ``docs/plugins.md`` describes the protocols with their shapes and units.
"""
