"""Plants: the protocol the loop is written against, the ideal point plant, and ``mujoco/`` (physics)."""
