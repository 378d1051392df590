"""Fine-tuning with the trunk frozen: the round behind ``TrainConfig(freeze_trunk=True)``.

The view backbone, the motion encoder and the first Transformer layers stay as the parent
model has them; their output (the tokens the last layer reads, ``Mobc.body``) is computed once
per sample and cached (:func:`trainer.bayes.cache_tokens`, as the Bayesian round does). The
last Transformer layer, the final norm and the three heads (:func:`trainer.bayes.
adapted_names`) are then trained with AdamW at the round's learning rate on the cached tokens,
for ``epochs`` passes, with eq. 5's loss and its options (``gamma_to``, ``iv_weight``, the masks).

Why: a round at full scale spends most of its time in the backbone, forward and backward, for
a few thousand new frames; and gradient descent on every weight from a fresh optimiser forgets
(issue "learn": D_Init-only routes fell 27.6 -> 19.6). Here a pass over 16,000 cached samples
takes seconds, so a round can afford many epochs, and what the trunk knows cannot be lost.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict

import torch
from torch.utils.data import DataLoader, Subset

from trainer.bayes import LABEL_KEYS, adapted_names, cache_tokens
from trainer.losses import mobc_loss
from trainer.model import Mobc

HEADS_EPOCHS = 20
"""Epochs over the cached tokens when the config gives none."""
HEADS_MAX_SAMPLES = 16000
"""Samples cached when the config gives no cap (the scale's per-epoch cap is about the cost of
backbone passes, which this round makes once)."""
CROSSFIT_MAX_SAMPLES = 4000
"""Natural training-side frames :func:`cross_fit` scores (as many as the held-out set's
``trainer.calibration.takeover_logits`` reads)."""


def heads_round(
    config,  # (trainer.train.TrainConfig)
    dataset,
    init: dict | None,
    on_epoch: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
    crossfit: tuple | None = None,
):  # (trainer.train.RoundResult)
    """The round; with ``crossfit = (natural_ds, folds)`` also the out-of-fold takeover logits
    of :func:`cross_fit` (``RoundResult.crossfit``)."""
    from trainer.train import RoundResult, evaluate_da

    if init is None:
        raise ValueError("freeze_trunk fine-tunes a model: pass init (the parent's weights)")
    train_ds, val_ds = dataset
    torch.manual_seed(config.seed)
    t0 = time.monotonic()
    model = Mobc(config.model)
    model.load_state_dict(init)
    model.eval()  # dropout off in the frozen trunk and while caching
    cap = config.max_samples if config.max_samples is not None else HEADS_MAX_SAMPLES
    extra = ("episode",) if crossfit is not None else ()
    cache = cache_tokens(model, train_ds, cap, batch_size=max(config.batch_size, 32), extra=extra)
    cache_s = time.monotonic() - t0
    names = set(adapted_names(model))
    history = _fit(model, cache, None, config, stop, on_epoch)
    model.eval()
    n_val = min(len(val_ds), config.max_val_samples or 1000)
    val_idx = torch.linspace(0, len(val_ds) - 1, n_val).long().tolist() if n_val else []
    val_loader = DataLoader(Subset(val_ds, val_idx), batch_size=config.batch_size)
    history[-1].update(evaluate_da(model, val_loader, torch.device("cpu")))
    if on_epoch is not None:
        on_epoch(dict(history[-1]))
    metrics = {
        "epochs": len(history),
        "amp_bf16": False,
        "train_samples": len(train_ds),
        "cached_samples": len(cache["tokens"]),
        "val_samples": len(val_ds),
        "final": history[-1],
        "best_val_da": history[-1].get("val_da"),
        "freeze_trunk": True,
        "adapted": sorted(names),
        "cache_s": round(cache_s, 1),
        "config": asdict(config) | {"model": config.model.to_dict()},
    }
    held = None
    if crossfit is not None:
        t1 = time.monotonic()
        held = cross_fit(config, init, cache, *crossfit, stop=stop)
        metrics["crossfit_s"] = round(time.monotonic() - t1, 1)
    metrics["wall_s"] = round(time.monotonic() - t0, 1)
    return RoundResult(model, history, metrics, crossfit=held)


def _fit(
    model: Mobc,
    cache: dict,
    rows: torch.Tensor | None,
    config,
    stop: threading.Event | None,
    on_epoch: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Train ``model``'s adapted weights on the cached ``rows`` (all when None) for the round's
    epochs; one history row per epoch. The trunk's weights are left trainable again after."""
    from trainer.train import RoundStopped, lr_at

    names = set(adapted_names(model))
    params = [p for n, p in model.named_parameters() if n in names]
    for n, p in model.named_parameters():
        p.requires_grad_(n in names)
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    epochs = config.epochs or HEADS_EPOCHS
    rows = torch.arange(len(cache["tokens"])) if rows is None else rows
    n = len(rows)
    bs = max(config.batch_size, 64)
    steps = epochs * math.ceil(n / bs)
    g = torch.Generator().manual_seed(config.seed + 7)
    history: list[dict] = []
    step = 0
    try:
        for epoch in range(epochs):
            if not config.model.no_transformer:
                model.encoder.layers[-1].train()  # its dropout; the cached trunk is fixed
            sums = {"loss": 0.0, "l_act": 0.0, "l_brk": 0.0, "l_to": 0.0}
            nb = 0
            for pick in torch.randperm(n, generator=g).split(bs):
                if stop is not None and stop.is_set():
                    raise RoundStopped(f"stopped in epoch {epoch + 1} of {epochs}")
                idx = rows[pick]
                for pg in opt.param_groups:
                    pg["lr"] = lr_at(step, steps, max(steps // 20, 1), config.lr)
                out = model.heads(model.tail(cache["tokens"][idx]))
                batch = {k: cache[k][idx] for k in LABEL_KEYS}
                loss, parts = mobc_loss(out, batch, config.gamma_to, config.iv_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, 1.0)
                opt.step()
                for k in sums:
                    sums[k] += float(parts[k])
                nb += 1
                step += 1
            row = {"epoch": epoch + 1, "epochs": epochs,
                   **{k: v / max(nb, 1) for k, v in sums.items()},
                   "lr": opt.param_groups[0]["lr"]}  # fmt: skip
            history.append(row)
            if on_epoch is not None and epoch < epochs - 1:
                on_epoch(dict(row))
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    model.eval()
    return history


def cross_fit(
    config,
    init: dict,
    cache: dict,
    natural_ds,
    folds: dict[int, int],
    stop: threading.Event | None = None,
    max_samples: int = CROSSFIT_MAX_SAMPLES,
) -> dict:
    """Out-of-fold takeover logits on the training side's deployment frames, for a
    calibration that one small held-out set does not decide.

    ``folds`` maps each training deployment episode to a fold; ``natural_ds`` serves those
    episodes' P_to frames un-augmented, at their natural ratio (as the held-out set is). For
    each fold the heads are trained from ``init``, as the round trains them, on the cached
    samples of every *other* episode (D_Init's, in no fold, always), and score the fold's
    natural frames. The pooled logits are those of a model that never saw their episode:
    scikit-learn's ``CalibratedClassifierCV(ensemble=False)``, on cached tokens. Returns
    ``{"logits", "labels", "episodes", "fold"}`` as numpy (at most ``max_samples`` frames,
    evenly spread)."""
    import numpy as np

    k = len(set(folds.values()))
    if k < 2:
        raise ValueError("cross-fitting needs training episodes in at least two folds")
    model = Mobc(config.model)
    model.load_state_dict(init)
    model.eval()
    nat = cache_tokens(model, natural_ds, max_samples, batch_size=max(config.batch_size, 32),
                       extra=("episode",))  # fmt: skip
    keep = nat["to_mask"] > 0.5
    nat_fold = torch.tensor([folds.get(int(e), -1) for e in nat["episode"]])
    row_fold = torch.tensor([folds.get(int(e), -1) for e in cache["episode"]])
    logits = torch.full((len(nat["tokens"]),), float("nan"))
    for f in sorted(set(folds.values())):
        m = Mobc(config.model)
        m.load_state_dict(init)
        m.eval()
        _fit(m, cache, torch.nonzero(row_fold != f).ravel(), config, stop)
        sel = torch.nonzero((nat_fold == f) & keep).ravel()
        with torch.inference_mode():
            for part in sel.split(512):
                logits[part] = m.heads(m.tail(nat["tokens"][part]))["to_logit"].float()
    got = keep & (nat_fold >= 0)
    return {"logits": logits[got].numpy(), "labels": nat["intervention"][got].numpy(),
            "episodes": nat["episode"][got].numpy().astype(np.int64),
            "fold": nat_fold[got].numpy()}  # fmt: skip
