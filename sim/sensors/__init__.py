"""Sensors: the only readers of true plant state. ``suite`` (what the loop calls), ``gps`` (leaders),
``range_azimuth`` (ideal plant), ``lidar`` (MuJoCo ray casting; imports mujoco), ``encoders`` (diffdrive)."""
