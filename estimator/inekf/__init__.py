"""The right-invariant EKF on SE2(3)."""
