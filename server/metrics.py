"""Prometheus metrics of the live server (prometheus-client, one registry per app so that
several apps in one process, as in the tests, do not collide). The loop thread only observes
its tick duration; everything else is read from the loop's counters when scraped."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

TICK_BUCKETS = (0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.0667, 0.1, 0.2, 0.5)


class LiveMetrics:
    def __init__(self, lv) -> None:  # (server.live.LiveServer)
        self.registry = r = CollectorRegistry()
        st = lv.loop.stats
        self.tick = Histogram("hilobc_tick_seconds", "Duration of one loop tick", registry=r,
                              buckets=TICK_BUCKETS)  # fmt: skip
        self.ticks = Counter("hilobc_ticks", "Loop ticks", registry=r)

        def gauge(name: str, doc: str, fn) -> None:
            Gauge(name, doc, registry=r).set_function(fn)

        gauge("hilobc_tick_rate_hz", "Achieved tick rate over the last second", lambda: st.rate_hz)
        gauge("hilobc_tick_overruns", "Ticks that ended past their slot", lambda: st.overruns)
        gauge("hilobc_recorder_queue_depth", "Frames and events not yet committed",
              lambda: lv.recorder.depth)  # fmt: skip
        gauge("hilobc_recorder_errors", "Recorder write errors", lambda: lv.recorder.errors)
        gauge("hilobc_intervention_frames", "Frames driven by the supervisor",
              lambda: st.intervention_frames)  # fmt: skip
        gauge("hilobc_deadman_stops", "Deadman stops", lambda: st.deadman_stops)
        gauge("hilobc_model_swaps", "Models swapped in", lambda: st.swaps)
        gauge("hilobc_active_model_version", "Model version serving (-1: base agent alone)",
              lambda: v if (v := lv.loop.served_version()) is not None else -1)  # fmt: skip
        gauge("hilobc_episodes_finished", "Episodes finished", lambda: st.episodes_finished)

    def on_tick(self, snap, dt: float) -> None:
        self.tick.observe(dt)
        self.ticks.inc()
