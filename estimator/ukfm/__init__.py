"""The unscented Kalman filter on the manifold (sigma-point peer of the ESKF)."""
