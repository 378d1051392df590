"""One training round: ``train_round(config, dataset, init=None) -> RoundResult``.

Pure: no globals; everything it uses comes in through its arguments, and it is seeded.

* Optimiser AdamW, lr 7.5e-4 (paper), weight decay 0.01; linear warm-up then cosine decay,
  stepped per batch.
* Scales: ``paper`` = 125 epochs with 15 of warm-up (the paper's schedule); ``smoke`` = a small
  CPU scale (4 epochs, 1 warm-up, at most 2000 training samples per epoch).
* Logged per epoch (the columns of the paper's Table V): total loss, L_act, L_brk, L_to,
  validation **DA** and validation action error.
* **DA** (spec section 9), on the validation intervention frames: a frame counts as correct
  when the model predicts that intervention is required (P_to > 0.5) *and* the action
  (|steer error| <= 0.1, |throttle error| <= 0.15, and the brake decision right, the decision
  being the brake head's logit > 0 against ``y_brk``). DA is the
  percentage of correct frames among a trajectory's intervention frames (spec section 9),
  averaged over the validation episodes that have any (``val_da``; ``val_da_frames`` pools all
  frames instead); it is None when the validation split holds no intervention
  frame (pi_0 on D_Init). Validation action error is the mean absolute (steer, throttle)
  error over all validation frames.
* Threads: the caller sets torch's thread count (``hilobc train --threads``); library code
  never does, so a trainer inside a bigger process does not change its neighbours. Mixed precision (bfloat16 autocast,
  fp32 master weights and fp32 losses) on CUDA, and on CPUs with native bf16 (AMX /
  AVX512-BF16, as on this machine): with channels-last convolutions it doubles training
  throughput here (bench/mobc_speed.py). ``amp="off"`` forces fp32.
* Several processes (``torchrun``, ``trainer.distributed``): each epoch's samples are sharded
  with ``DistributedSampler``, the model is wrapped in DistributedDataParallel, and each rank
  takes ``batch_size / N`` of every batch, so the ranks together step on the single-process
  run's batches; rank 0 alone validates. Heads-only and bayes rounds are single-process.
* Warm start: ``init`` is a state dict (e.g. the active model's) loaded before training.
* Hooks: ``on_epoch(row)`` after each epoch's validation (progress for a dashboard or a
  worker); ``stop`` (a ``threading.Event``) is checked before every batch and raises
  :class:`RoundStopped`, so a round can be cancelled within one batch.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import torch
from torch import nn
from torch.utils.data import DataLoader, Subset
from torch.utils.data.distributed import DistributedSampler

from trainer.distributed import context
from trainer.losses import mobc_loss
from trainer.model import Mobc, MobcConfig

MODES = ("full", "finetune", "bayes")
SCALES = {"smoke": (4, 1, 2000), "paper": (125, 15, None)}
"""scale -> (epochs, warm-up epochs, max training samples per epoch)."""


@dataclass(frozen=True)
class TrainConfig:
    model: MobcConfig = field(default_factory=MobcConfig)
    scale: str = "smoke"
    lr: float = 7.5e-4
    weight_decay: float = 0.01
    batch_size: int = 16
    workers: int = 0
    seed: int = 0
    epochs: int | None = None
    """Override the scale's epoch count."""
    max_samples: int | None = None
    """Override the scale's cap on training samples per epoch."""
    max_val_samples: int | None = None
    """Cap on validation samples (default: all at paper scale, 1000 otherwise)."""
    amp: str = "auto"
    """'auto' (bf16 autocast where the device supports it natively) or 'off'."""
    mode: str = "finetune"
    """'full' (from scratch: the caller passes no ``init``), 'finetune' (gradient descent on
    every weight from ``init``) or 'bayes' (the SGVB posterior update of the last layers from
    ``init``: ``trainer.bayes``)."""
    bayes: dict = field(default_factory=dict)
    """``trainer.bayes.BayesConfig`` overrides for mode 'bayes'."""
    gamma_to: float = 2.0
    """Focal gamma of the takeover loss (``trainer.losses``; 0 = cross-entropy)."""
    iv_weight: float = 1.0
    """Weight of demonstrated intervention frames in the action losses."""
    micro_batches: int = 1
    """Split each batch into this many micro-batches and accumulate their gradients (less
    memory per step; with N, one process takes the steps N DDP ranks take: BatchNorm sees the
    same samples, and dropout draws the same masks)."""
    freeze_trunk: bool = False
    """Mode 'finetune': train only the last Transformer layer, the final norm and the heads
    (``trainer.bayes.adapted_names``) on cached trunk tokens: a round then costs one
    forward pass of the backbone per sample, and cannot forget what the trunk knows."""
    calibration_folds: int = 0
    """With ``freeze_trunk``: calibrate P_to on out-of-fold logits of this many folds of the
    training episodes (``trainer.heads.cross_fit``) instead of on half of the held-out
    episodes; 0 = the held-out half. Costs one heads fit per fold."""

    def __post_init__(self) -> None:
        import math as _m

        if not isinstance(self.micro_batches, int) or not 1 <= self.micro_batches <= 64:
            raise ValueError(f"micro_batches must be an integer in [1, 64], got "
                             f"{self.micro_batches!r}")  # fmt: skip
        if self.batch_size % self.micro_batches:
            raise ValueError(f"the batch ({self.batch_size}) must split evenly into "
                             f"{self.micro_batches} micro-batches")  # fmt: skip

        for k in ("gamma_to", "iv_weight"):
            v = getattr(self, k)
            if not isinstance(v, int | float) or not _m.isfinite(v) or v < 0 or v > 100:
                raise ValueError(f"{k} must be a finite number in [0, 100], got {v!r}")
        f = self.calibration_folds
        if not isinstance(f, int) or isinstance(f, bool) or not (f == 0 or 2 <= f <= 10):
            raise ValueError(f"calibration_folds must be 0 or an integer in [2, 10], got {f!r}")
        if f and (not self.freeze_trunk or self.mode == "bayes"):
            raise ValueError("calibration_folds needs freeze_trunk (folds refit the heads on "
                             "cached trunk tokens)")  # fmt: skip
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; use {', '.join(MODES)}")
        if self.scale not in SCALES:
            raise ValueError(f"unknown scale {self.scale!r}; use {', '.join(SCALES)}")
        if self.amp not in ("auto", "off"):
            raise ValueError("amp must be 'auto' or 'off'")
        if self.lr <= 0 or self.batch_size < 1:
            raise ValueError("lr must be > 0 and batch_size >= 1")


class RoundStopped(Exception):
    """The round's stop event was set; nothing was saved."""


@dataclass
class RoundResult:
    model: Mobc
    history: list[dict]
    """One row per epoch: epoch, loss, l_act, l_brk, l_to, val_da, val_action_error, lr."""
    metrics: dict
    posterior_std: dict | None = None
    """Mode 'bayes': the posterior spread of the adapted weights (saved with the checkpoint)."""
    crossfit: dict | None = None
    """With ``TrainConfig.calibration_folds``: the out-of-fold takeover logits on the training
    side's deployment frames (``trainer.heads.cross_fit``), for the calibration."""


def amp_enabled(device: torch.device, mode: str = "auto") -> bool:
    """Whether bf16 autocast runs natively (CUDA, or a CPU with AMX / AVX512-BF16)."""
    if mode == "off":
        return False
    if device.type == "cuda":
        return True
    return bool(
        torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
    )


def lr_at(step: int, total: int, warmup: int, base: float) -> float:
    """Linear warm-up for ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return base * (step + 1) / warmup
    t = (step - warmup) / max(total - warmup, 1)
    return base * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


@torch.no_grad()
def evaluate_da(model: Mobc, loader: DataLoader, device: torch.device) -> dict:
    """Validation DA (per trajectory, then averaged; and pooled over frames) and action error."""
    model.eval()
    per_ep: dict[int, list[int]] = {}  # episode -> [intervention frames, correct]
    err_sum = 0.0
    n = 0
    p_sum = [0.0, 0.0]  # P_to summed over intervention / non-intervention frames
    p_n = [0, 0]
    for b in loader:
        b = {k: v.to(device) for k, v in b.items()}
        out = model.predict(b["images"], b["motion"], b.get("targets"))
        a = b["action"]
        e_s = (out["steer"] - a[:, 0]).abs()
        e_t = (out["throttle"] - a[:, 1]).abs()
        brake_ok = (out["brake_logit"] > 0) == (b["brake"] > 0.5)  # y_brk is 0/1
        # DA counts the demonstrated interventions (a lead-up frame is a P_to positive with no
        # action to match); the P_to figures cover the frames that train P_to.
        m = b["act_mask"] > 0.5 if "act_mask" in b else torch.ones_like(b["intervention"] > 0)
        pos = b["intervention"] > 0.5
        iv = pos & m
        ok = iv & (torch.sigmoid(out["to_logit"]) > 0.5) & (e_s <= 0.1) & (e_t <= 0.15) & brake_ok
        eps = b["episode"].tolist() if "episode" in b else [0] * len(a)
        for ep, i, o in zip(eps, iv.tolist(), ok.tolist(), strict=True):
            c = per_ep.setdefault(ep, [0, 0])
            c[0] += int(i)
            c[1] += int(o)
        p_to = torch.sigmoid(out["to_logit"]).float()
        tm = b["to_mask"] > 0.5 if "to_mask" in b else torch.ones_like(pos)
        for k, sel in ((0, pos & tm), (1, ~pos & tm)):
            p_sum[k] += float(p_to[sel].sum())
            p_n[k] += int(sel.sum())
        # Action error over the frames whose action is a label (not D_Dep's P_to-only ones).
        err_sum += float(((e_s + e_t)[m]).sum() / 2)
        n += int(m.sum())
    with_iv = [c for c in per_ep.values() if c[0]]
    n_iv = sum(c[0] for c in with_iv)
    # Undefined (None, not NaN: manifests are strict JSON) without intervention frames,
    # e.g. for pi_0, whose D_Init holds expert drives only.
    return {
        "val_da": 100.0 * sum(c[1] / c[0] for c in with_iv) / len(with_iv) if with_iv else None,
        "val_da_frames": 100.0 * sum(c[1] for c in with_iv) / n_iv if n_iv else None,
        "val_intervention_frames": n_iv,
        "val_action_error": err_sum / max(n, 1),
        "val_p_to_intervention": p_sum[0] / p_n[0] if p_n[0] else None,
        "val_p_to_other": p_sum[1] / p_n[1] if p_n[1] else None,
    }


def _shard_seed(seed: int, step: int, shard: int) -> int:
    """The RNG seed of one micro-batch (a fixed mix of its three coordinates)."""
    return (seed * 1_000_003 + step * 7_919 + shard) % (2**63 - 1)


class _Predict(nn.Module):
    """``Mobc.predict`` as ``forward``: DistributedDataParallel syncs gradients of what its
    ``forward`` ran."""

    def __init__(self, model: Mobc) -> None:
        super().__init__()
        self.model = model

    def forward(self, images, motion, targets=None):
        return self.model.predict(images, motion, targets)


def train_round(
    config: TrainConfig,
    dataset,
    init: dict | None = None,
    progress: bool = False,
    on_epoch: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
    crossfit: tuple | None = None,
) -> RoundResult:
    """Train MOBC on ``dataset = (train_ds, val_ds)`` (torch Datasets yielding
    :class:`trainer.dataset.FrameWindowDataset` items); ``crossfit = (natural_ds, folds)``
    with ``freeze_trunk`` (``trainer.heads.cross_fit``)."""
    if crossfit is not None and not config.freeze_trunk:
        raise ValueError("cross-fitting needs freeze_trunk")
    if config.mode == "bayes":
        return bayes_round(config, dataset, init, on_epoch, stop)
    if config.freeze_trunk:
        from trainer.heads import heads_round

        return heads_round(config, dataset, init, on_epoch, stop, crossfit)
    train_ds, val_ds = dataset
    ddp = context()  # rank 0 of 1 unless under torchrun (trainer.distributed)
    micro = config.micro_batches
    if config.batch_size % (ddp.world * micro):
        raise ValueError(f"the batch ({config.batch_size}) must split evenly over {ddp.world} "
                         f"rank(s) x {micro} micro-batch(es)")  # fmt: skip
    torch.manual_seed(config.seed)
    g = torch.Generator().manual_seed(config.seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    epochs, warm, cap = SCALES[config.scale]
    if config.epochs is not None:
        epochs, warm = config.epochs, min(warm, max(config.epochs - 1, 0))
    model = Mobc(config.model).to(device)
    if init is not None:
        model.load_state_dict(init)
    amp = amp_enabled(device, config.amp)
    model = model.to(memory_format=torch.channels_last)  # faster convolutions, same maths
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    net: nn.Module | None = None
    if ddp.on:  # gradients averaged over the ranks; each rank takes its share of every batch
        net = nn.parallel.DistributedDataParallel(_Predict(model))
    per_rank = config.batch_size // ddp.world
    cap = config.max_samples if config.max_samples is not None else cap
    n_train = len(train_ds) if cap is None else min(len(train_ds), cap)
    steps_per_epoch = max(1, math.ceil(n_train / config.batch_size))
    total, warm_steps = epochs * steps_per_epoch, warm * steps_per_epoch
    # Validation: every sample at paper scale; at smoke scale (or with a cap on training
    # samples) at most 1000, evenly spread, so a big database does not make it dominate.
    n_val = (
        len(val_ds)
        if (cap is None and config.max_val_samples is None)
        else min(len(val_ds), config.max_val_samples or 1000)
    )
    val_idx = torch.linspace(0, len(val_ds) - 1, n_val).long().tolist() if n_val else []
    val_loader = DataLoader(
        Subset(val_ds, val_idx), batch_size=config.batch_size, num_workers=config.workers
    )
    history: list[dict] = []
    step = 0
    bar = None
    if progress and ddp.main:
        from tqdm import tqdm

        bar = tqdm(
            total=total,
            desc=f"train ({config.scale}) epoch 1/{epochs}",
            unit="batch",
            file=sys.stderr,
        )
    for epoch in range(epochs):
        model.train()
        idx = torch.randperm(len(train_ds), generator=g)[:n_train].tolist()  # same on all ranks
        part = Subset(train_ds, idx)
        # Rank r takes positions r, r + N, ... of the epoch's order: its batch k and the other
        # ranks' together are the single-process run's batch k.
        sampler = (DistributedSampler(part, ddp.world, ddp.rank, shuffle=False)
                   if ddp.on else None)  # fmt: skip
        loader = DataLoader(part, batch_size=per_rank, sampler=sampler,
                            num_workers=config.workers)  # fmt: skip
        sums = {"loss": 0.0, "l_act": 0.0, "l_brk": 0.0, "l_to": 0.0}
        nb = 0
        if bar is not None:
            bar.set_description(f"train ({config.scale}) epoch {epoch + 1}/{epochs}")
        for b in loader:
            if ddp.any(stop is not None and stop.is_set()):
                if bar is not None:
                    bar.close()
                raise RoundStopped(f"stopped in epoch {epoch + 1} of {epochs}")
            b = {k: v.to(device) for k, v in b.items()}
            for pg in opt.param_groups:
                pg["lr"] = lr_at(step, total, warm_steps, config.lr)
            opt.zero_grad(set_to_none=True)
            info = dict.fromkeys(sums, 0.0)
            for j in range(micro):
                mb = {k: v[j::micro] for k, v in b.items()} if micro > 1 else b
                # Dropout masks depend on (seed, step, shard) only, so N ranks and one process
                # with N micro-batches take the same steps (shard = the sample positions
                # taken: rank + N x micro-batch).
                torch.manual_seed(_shard_seed(config.seed, step, ddp.rank + ddp.world * j))
                sync = net is None or j == micro - 1  # DDP averages once, after the last
                with contextlib.nullcontext() if sync else net.no_sync():
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                        if net is not None:
                            out = net(mb["images"], mb["motion"], mb.get("targets"))
                        else:
                            out = model.predict(mb["images"], mb["motion"], mb.get("targets"))
                    loss, parts = mobc_loss(out, mb, config.gamma_to, config.iv_weight)
                    (loss / micro).backward()
                for k in info:
                    info[k] += float(parts[k]) / micro
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            for k in sums:
                sums[k] += info[k]
            nb += 1
            step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{info['loss']:.3f}")
        row = {
            "epoch": epoch + 1,
            "epochs": epochs,  # the round's ETA (workflow.round_queue) counts the rest from it
            **ddp.mean({k: v / max(nb, 1) for k, v in sums.items()}),
            "lr": opt.param_groups[0]["lr"],
        }
        if bar is not None:
            bar.set_description(f"validating epoch {epoch + 1}/{epochs} ({n_val} samples)")
        if ddp.main:  # one validation (the ranks hold the same weights); the others wait
            row.update(evaluate_da(model, val_loader, device))
        row = ddp.broadcast(row)
        history.append(row)
        if bar is not None:
            da = "n/a" if row["val_da"] is None else f"{row['val_da']:.1f}%"
            bar.write(
                f"epoch {epoch + 1}/{epochs}: loss {row['loss']:.3f}  val DA {da}", file=sys.stderr
            )
        if on_epoch is not None and ddp.main:
            on_epoch(dict(row))
    if bar is not None:
        bar.close()
    model.eval()
    model = model.to(memory_format=torch.contiguous_format)
    last = history[-1] if history else {}
    metrics = {
        "epochs": epochs,
        "amp_bf16": amp,
        "train_samples": len(train_ds),
        "val_samples": len(val_ds),
        "ranks": ddp.world,
        "final": last,
        "best_val_da": max((h["val_da"] for h in history if h["val_da"] is not None), default=None),
        "config": asdict(config) | {"model": config.model.to_dict()},
    }
    return RoundResult(model.cpu(), history, metrics)


def bayes_round(
    config: TrainConfig,
    dataset,
    init: dict | None,
    on_epoch: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
) -> RoundResult:
    """Mode 'bayes': the SGVB posterior update of ``init`` (``trainer.bayes``), then the same
    validation as a training round (DA and action error). The result's model carries
    ``posterior_std``."""
    from trainer.bayes import BayesConfig, bayes_update
    from trainer.cvae import CvaeConfig

    if init is None:
        raise ValueError("mode 'bayes' updates a model: pass init (the active model's weights)")
    train_ds, val_ds = dataset
    torch.manual_seed(config.seed)
    model = Mobc(config.model)
    model.load_state_dict(init)
    kw = dict(config.bayes)
    if "cvae" in kw and isinstance(kw["cvae"], dict):
        kw["cvae"] = CvaeConfig(**kw["cvae"])
    cap = config.max_samples if config.max_samples is not None else SCALES[config.scale][2]
    bcfg = BayesConfig(**{"seed": config.seed, "max_samples": cap, **kw})
    if config.epochs is not None:
        bcfg = replace(bcfg, epochs=config.epochs)
    t0 = time.monotonic()
    model, sigma, bm = bayes_update(model, train_ds, bcfg, stop=stop, on_epoch=on_epoch)
    n_val = min(len(val_ds), config.max_val_samples or 1000)
    val_idx = torch.linspace(0, len(val_ds) - 1, n_val).long().tolist() if n_val else []
    val_loader = DataLoader(Subset(val_ds, val_idx), batch_size=config.batch_size)
    row = {"epoch": bcfg.epochs, **bm["final_parts"], "lr": bcfg.lr,
           "nll": bm["history"][-1]["nll"], "kl": bm["history"][-1]["kl"]}  # fmt: skip
    row.update(evaluate_da(model, val_loader, torch.device("cpu")))
    metrics = {
        "epochs": bcfg.epochs,
        "amp_bf16": False,
        "train_samples": len(train_ds),
        "val_samples": len(val_ds),
        "final": row,
        "best_val_da": row["val_da"],
        "bayes": bm,
        "wall_s": round(time.monotonic() - t0, 1),
        "config": asdict(config) | {"model": config.model.to_dict()},
    }
    return RoundResult(model, [row], metrics, sigma)
