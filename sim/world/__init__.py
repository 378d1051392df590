"""The world: stepped at a fixed control rate (:mod:`sim.world.core`), with background traffic
and lights (:mod:`sim.world.traffic`), the control mapping (:mod:`sim.world.control`), weather
and time of day (:mod:`sim.world.conditions`) and LB-1.0 scoring (:mod:`sim.world.scoring`)."""
