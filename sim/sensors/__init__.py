"""Sensors: the three ego cameras (:mod:`sim.sensors.cameras`) and the simulated object detector
(:mod:`sim.sensors.perception`) that non-privileged agents see."""
