"""The attitude-only multiplicative EKF (AHRS)."""
