"""Shared estimator parts: state layout, parameter and status slots, SO(3)/SE2(3), the update, the
published snapshot, alignment and the kernel pieces every filter uses."""
