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


def heads_round(
    config,  # (trainer.train.TrainConfig)
    dataset,
    init: dict | None,
    on_epoch: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
):  # (trainer.train.RoundResult)
    from trainer.train import RoundResult, RoundStopped, evaluate_da, lr_at

    if init is None:
        raise ValueError("freeze_trunk fine-tunes a model: pass init (the parent's weights)")
    train_ds, val_ds = dataset
    torch.manual_seed(config.seed)
    t0 = time.monotonic()
    model = Mobc(config.model)
    model.load_state_dict(init)
    model.eval()  # dropout off in the frozen trunk and while caching
    cap = config.max_samples if config.max_samples is not None else HEADS_MAX_SAMPLES
    cache = cache_tokens(model, train_ds, cap, batch_size=max(config.batch_size, 32))
    cache_s = time.monotonic() - t0
    names = set(adapted_names(model))
    params = [p for n, p in model.named_parameters() if n in names]
    for n, p in model.named_parameters():
        p.requires_grad_(n in names)
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    epochs = config.epochs or HEADS_EPOCHS
    n = len(cache["tokens"])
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
            for idx in torch.randperm(n, generator=g).split(bs):
                if stop is not None and stop.is_set():
                    raise RoundStopped(f"stopped in epoch {epoch + 1} of {epochs}")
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
            row = {"epoch": epoch + 1, **{k: v / max(nb, 1) for k, v in sums.items()},
                   "lr": opt.param_groups[0]["lr"]}  # fmt: skip
            history.append(row)
            if on_epoch is not None and epoch < epochs - 1:
                on_epoch(dict(row))
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    model.eval()
    n_val = min(len(val_ds), config.max_val_samples or 1000)
    val_idx = torch.linspace(0, len(val_ds) - 1, n_val).long().tolist() if n_val else []
    val_loader = DataLoader(Subset(val_ds, val_idx), batch_size=config.batch_size)
    history[-1].update(evaluate_da(model, val_loader, torch.device("cpu")))
    if on_epoch is not None:
        on_epoch(dict(history[-1]))
    metrics = {
        "epochs": epochs,
        "amp_bf16": False,
        "train_samples": len(train_ds),
        "cached_samples": n,
        "val_samples": len(val_ds),
        "final": history[-1],
        "best_val_da": history[-1].get("val_da"),
        "freeze_trunk": True,
        "adapted": sorted(names),
        "cache_s": round(cache_s, 1),
        "wall_s": round(time.monotonic() - t0, 1),
        "config": asdict(config) | {"model": config.model.to_dict()},
    }
    return RoundResult(model, history, metrics)
