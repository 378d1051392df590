"""The Training tab's line for an evaluation (``webui.training_tab.evaluation_line``): queued,
running with its routes so far, finished with its DS per group, and the requester's text
escaped before viser's markdown (which renders raw HTML)."""

from webui.training_tab import evaluation_line

EV = {"id": 7, "status": "running", "agent": "weak", "suite": "long", "model": "weak-opt",
      "queue_position": None, "waiting_for": None, "routes_done": 5, "routes_total": 32,
      "groups": {}, "error": None}  # fmt: skip


def test_each_state_says_what_a_researcher_waits_for():
    assert evaluation_line(EV) == (
        "evaluation **7** running · weak + weak\\-opt on long · route 5/32 done"
    )
    queued = {**EV, "status": "queued", "queue_position": 2, "waiting_for": "round 3 goes first"}
    assert evaluation_line(queued).endswith("position 2 in the queue · waiting: round 3 goes first")
    done = {**EV, "status": "finished", "routes_done": 32,
            "groups": {"long": {"ds": 85.81, "rc": 99.1, "is": 0.867, "n": 32}}}  # fmt: skip
    assert evaluation_line(done).endswith("on long · long DS 85.8")
    failed = {**EV, "status": "cancelled", "routes_done": 0, "error": "cancelled on request"}
    assert evaluation_line(failed).endswith("on long · cancelled on request")


def test_the_requesters_text_is_escaped():
    line = evaluation_line({**EV, "model": "<img src=x onerror=alert(1)>", "suite": "*bold*"})
    assert "<img" not in line and "&lt;img" in line
    assert "\\*bold\\*" in line
