"""Robot-gated intervention (beyond the paper): the learned policy itself asks for a takeover
when it is unsure, before the rule trigger T (eq. 3) fires.

The paper's supervision is *human-gated*: a person watches, the rule trigger alerts them, and
they take over. In a *robot-gated* scheme (e.g. AIM, ICML 2025) the policy requests help from
its own signals, so a supervisor need not watch every frame. MOBC has two such signals:

* ``P_to``, its takeover head, trained on where supervisors did take over (eq. 5's L_to);
* the epistemic ``uncertainty`` of its action under the Bayesian posterior (``trainer.bayes``).

A :class:`RobotGate` turns them into a request: either above its threshold (a threshold left
``None`` is not used). The episode runner (:mod:`sim.hil.episode`) passes the request to the
supervisor beside T; a simulated supervisor with ``attention="requests"`` takes over only when
asked (T over its threshold, or the gate), the live dashboard raises its takeover alert.
"""

from __future__ import annotations

from dataclasses import dataclass

REQUEST_REASONS = ("p_to", "uncertainty")
"""Why the robot asked for a takeover."""


@dataclass(frozen=True)
class RobotGate:
    """Requests a takeover when P_to or the uncertainty crosses its threshold."""

    p_to: float | None = None
    """Request when P_to is above this (in (0, 1)); None: P_to asks nothing."""
    uncertainty: float | None = None
    """Request when the epistemic uncertainty is above this (> 0, in action units); None: the
    uncertainty asks nothing (a model without a posterior has none)."""

    def __post_init__(self) -> None:
        if self.p_to is None and self.uncertainty is None:
            raise ValueError("a robot gate needs a P_to or an uncertainty threshold")
        if self.p_to is not None and not (0.0 < self.p_to < 1.0):
            raise ValueError(f"the gate's P_to threshold must be in (0, 1), got {self.p_to}")
        if self.uncertainty is not None and not self.uncertainty > 0.0:
            raise ValueError(
                f"the gate's uncertainty threshold must be > 0, got {self.uncertainty}"
            )

    def request(self, p_to: float | None, uncertainty: float | None) -> str | None:
        """The reason this frame's signals ask for a takeover ('p_to' | 'uncertainty'), or None."""
        if self.p_to is not None and p_to is not None and p_to > self.p_to:
            return "p_to"
        if (
            self.uncertainty is not None
            and uncertainty is not None
            and uncertainty > self.uncertainty
        ):
            return "uncertainty"
        return None

    def to_json(self) -> dict:
        return {"p_to": self.p_to, "uncertainty": self.uncertainty}


__all__ = ["REQUEST_REASONS", "RobotGate"]
