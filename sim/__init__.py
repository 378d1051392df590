"""The driving world and the supervision machinery. The folders are the architecture:

* :mod:`sim.road`: road networks (one builder per scenario in :mod:`sim.road.scenarios`),
  routes composed of them, and the route plan (desired path, speed, clearances);
* :mod:`sim.world`: the world stepped at the control rate (:mod:`sim.world.core`), background
  traffic and lights, the control mapping, conditions and scoring;
* :mod:`sim.vocab`: the vocabulary, one definition each (views, intervention kinds, motion
  fields, route targets, the brake threshold), the only module storage takes from ``sim``;
* :mod:`sim.sensors`: the three ego cameras, the ground they render, the simulated detector;
* :mod:`sim.agents`: the privileged expert, the base agents, the command-following controller;
* :mod:`sim.hil`: the human-in-the-loop machinery: episodes (eq. 4 arbitration), simulated
  supervisors, the takeover trigger, noise injection, suite evaluation;
* :mod:`sim.envs`, :mod:`sim.video`, :mod:`sim.jobs`: the Gymnasium environment, videos of
  drives, process pools that stop cleanly (and Ray tasks).

`sim` imports nothing from the rest of HiL-OBC Lab. Importing it does no work; worlds are built
explicitly with :class:`sim.world.core.World`.
"""
