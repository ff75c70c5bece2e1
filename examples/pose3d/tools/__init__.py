"""Offline tools of the pose3d example (the mocap converter that builds ``data/``)."""
