"""Sensors: the three ego cameras (:mod:`sim.sensors.cameras`), the ground and the looks they
render (:mod:`sim.sensors.ground`), and the simulated object detector
(:mod:`sim.sensors.perception`) that non-privileged agents see."""
