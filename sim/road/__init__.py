"""The road: networks (:mod:`sim.road.network`, one builder per scenario in
:mod:`sim.road.scenarios`), routes composed of them, and the route plan the ego drives by."""
