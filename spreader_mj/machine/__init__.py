"""The machine: frames, parts and MJCF scenes built with ``mujoco.MjSpec`` (imports only ``config``)."""
