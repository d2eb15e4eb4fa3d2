"""Firmware simulation: the deterministic scheduler, sensor drivers, estimator task and telemetry.

``firmware.Firmware`` is the whole flight controller as one object, fed by link receive ports.

This is what would run on the flight controller. It composes ``links`` (drivers) and
``estimator`` (kernels). It never imports ``hil`` or ``tools``: firmware never sees the
simulator or the truth.
"""
