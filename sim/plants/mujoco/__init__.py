"""The MuJoCo plant: ``scene`` (MjSpec composition), ``physics`` (named accessors), ``drive`` (drive laws,
pure numpy) and ``plant`` (the :class:`~sim.plants.protocol.Plant`). Only this package and the lidar import
``mujoco``."""
