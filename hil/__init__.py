"""Hardware-in-the-loop side: JSBSim plant, truth, sensor models, scenarios, and the run composer.

``hil`` composes plant -> sensors -> links -> firmware into one run and keeps the truth aside
for scoring. It may import ``links`` and ``firmware_sim``, never ``estimator`` (the firmware's
snapshot layout comes through ``firmware_sim.firmware``) or ``tools``.
"""
