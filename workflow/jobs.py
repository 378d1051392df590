"""What a trainer worker (``trainer.worker``) runs: the online rounds and the queued
evaluations of this layer, handed to it by the server and by ``hilobc trainer`` (the worker sits
below this layer and never imports it)."""

from __future__ import annotations

from trainer.worker import Jobs
from workflow.evaluations import run_queued_evaluation
from workflow.rounds import run_queued_round

JOBS = Jobs(round=run_queued_round, evaluation=run_queued_evaluation)
"""A training round (D_EH, train, validate against pi_opt, promote), then evaluations."""
