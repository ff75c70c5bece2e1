"""PoseKAN 2D-to-3D human pose lifting, built on graphkan's public API."""
