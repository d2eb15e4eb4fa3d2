"""Replay of real PX4 flight logs (ULog) through the firmware (issue 14).

``replay.ulog_reader`` reads a log into sensor arrays and references, ``replay.ports`` turns them into
``links.messages`` records on two receive ports (the firmware's IMU and sensor ports), ``replay.params_map``
maps the log's EKF2 parameters to ours, ``replay.compare`` scores the estimate against the log's reference
and ``replay.run`` drives one replay. The layer sits beside ``hil``: it imports ``firmware_sim`` and
``links`` only (tools → hil | replay → firmware_sim).
"""
