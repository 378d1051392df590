"""Multi-process training with torch.distributed (DDP), for ``hilobc train --distributed`` run
under ``torchrun --nproc-per-node N`` (issue "deploy").

* :func:`init_from_env` joins the process group that torchrun describes in the environment
  (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``...): NCCL on CUDA, gloo on the CPU.
* ``hilobc trainer --distributed`` (the external trainer under torchrun): rank 0 claims a
  round and broadcasts its id, every rank trains it, rank 0 alone validates and promotes;
  evaluations run on rank 0. A round that fails mid-training ends the trainer (torchrun then
  stops every rank, and compose restarts it) rather than leave a rank waiting.
* :func:`context` says which rank this process is; a process outside torchrun is rank 0 of 1,
  so single-process code paths are the same code.
* The training loop (``trainer.train.train_round``) shards each epoch's samples with
  ``DistributedSampler``, wraps the model in ``DistributedDataParallel`` (gradients averaged
  across ranks at every step) and splits the batch, so the ranks together take the
  single-process run's batches. Rank 0 alone validates, writes the checkpoint and registers
  it; the other ranks wait for it (:meth:`Dist.barrier`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Dist:
    """Where this process stands in the process group."""

    rank: int
    """This process's rank, 0 .. world - 1."""
    world: int
    """How many processes train together (1: not distributed)."""

    @property
    def main(self) -> bool:
        """Rank 0: the one that validates, writes and registers."""
        return self.rank == 0

    @property
    def on(self) -> bool:
        return self.world > 1

    def barrier(self) -> None:
        if self.on:
            dist.barrier()

    def broadcast(self, obj: Any) -> Any:  # (any picklable value)
        """Rank 0's ``obj`` on every rank (a no-op alone)."""
        if not self.on:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def any(self, flag: bool) -> bool:
        """Whether any rank's ``flag`` is set (a stop seen by one rank stops them all at the
        same batch)."""
        if not self.on:
            return flag
        t = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(t)
        return bool(t.item() > 0)

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """The mean of each value across ranks (for logged losses)."""
        if not self.on or not values:
            return values
        t = torch.tensor([values[k] for k in values], dtype=torch.float64)
        dist.all_reduce(t)
        return {k: float(v) / self.world for k, v in zip(values, t.tolist(), strict=True)}


def context() -> Dist:
    """This process's place (rank 0 of 1 when no process group is initialised)."""
    if dist.is_available() and dist.is_initialized():
        return Dist(dist.get_rank(), dist.get_world_size())
    return Dist(0, 1)


def launched_by_torchrun() -> bool:
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ and "MASTER_ADDR" in os.environ


def init_from_env(command: str = "train") -> Dist:
    """Join torchrun's process group (NCCL with CUDA, else gloo); raises RuntimeError when the
    process was not started by torchrun (``command`` names the hilobc command in the hint)."""
    if not launched_by_torchrun():
        raise RuntimeError(
            f"--distributed runs under torchrun: torchrun --nproc-per-node N -m hilobc "
            f"{command} --distributed ... (RANK, WORLD_SIZE and MASTER_ADDR are not set)"
        )
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        # A distributed trainer's helper ranks wait at a broadcast while rank 0 validates or
        # runs an evaluation alone (tens of minutes on a CPU): a long collective timeout.
        dist.init_process_group(backend, timeout=timedelta(hours=6))
    return context()


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
