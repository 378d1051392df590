"""The human-in-the-loop machinery: episodes and eq. 4 arbitration (:mod:`sim.hil.episode`),
simulated supervisors, the takeover trigger (eq. 3), steering-noise injection and suite
evaluation."""
