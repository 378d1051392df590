"""The MOBC loss (paper eq. 5):

    L = 1.0 * MSE(action, a_human) + 0.8 * Focal(brake, y_brk) + 1.2 * Focal(takeover, I_human)

* ``L_act``: mean squared error of (steer, throttle, brake) against the label. **Labels**: on an
  intervention frame the label is ``a_human``; on a frame without intervention it is the
  executed (accepted) action, and ``I_human = 0``; in noise-injected expert drives
  (``hilobc collect --noise``) the perturbation is not accepted, and the expert's own action
  ``a_base`` is the label. ``y_brk`` is 1 when the label brakes at all
  (brake > ``sim.vocab.BRAKE_ON`` = 0.05, i.e. more than 0.4 m/s^2): the expert's IDM
  brakes gently (about 3 m/s^2, brake ~0.4) far more often than hard, so a "> 0.5" label would
  teach coasting where it should brake.
* **Masks**: ``L_act`` and ``L_brk`` average over the samples with ``act_mask`` = 1 only; the
  supervised deployment frames without intervention (D_Dep, :mod:`storage.datasets`) have
  ``act_mask`` = 0: they teach P_to (``I_human = 0``), not the action, since a base agent's own
  action is no demonstration. ``L_to`` averages over every sample.
* ``L_brk`` and ``L_to``: binary focal loss (Lin et al. 2017) with alpha = 0.5 and gamma = 2:
  ``FL(p_t) = -alpha_t (1 - p_t)^gamma log(p_t)``, averaged over the batch. alpha = 0.5 weighs
  both classes alike (Lin et al.'s 0.25 down-weights the positives): both probabilities are
  used against fixed thresholds (brake decision and DA at 0.5; P_to in eq. 4 arbitration), so
  they must not be biased low; gamma = 2 does the focusing on hard frames. ``gamma_to`` sets
  the takeover head's gamma (an option: with gamma = 2 the loss-optimal output for a true rate
  of 1 % is about 0.15, which the round's calibration, ``trainer.calibration``, then undoes).
* **Options** (issue "learn"): ``to_mask`` (a batch key) limits ``L_to`` to the frames that
  train P_to (D_Init's expert frames do not: ``storage.datasets``); ``iv_weight`` weighs the
  demonstrated intervention frames in ``L_act`` and ``L_brk`` (the supervisor's corrections are
  what the action head must stand in for).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

G_ACT, G_BRK, G_TO = 1.0, 0.8, 1.2
ALPHA, GAMMA = 0.5, 2.0


def focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = ALPHA, gamma: float = GAMMA
) -> torch.Tensor:
    """Mean binary focal loss of ``logits`` against 0/1 ``targets``."""
    return _masked_mean(focal_terms(logits, targets, alpha, gamma), None)


def focal_terms(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = ALPHA, gamma: float = GAMMA
) -> torch.Tensor:
    """Per-sample binary focal loss."""
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p = torch.sigmoid(logits)
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return a_t * (1 - p_t) ** gamma * ce


def _masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean()
    # Mean over the samples whose label counts; 0 (with a gradient path) when none does.
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def mobc_loss(
    out: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    gamma_to: float = GAMMA,
    iv_weight: float = 1.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The total loss and its parts (``l_act``, ``l_brk``, ``l_to``), in fp32 (also under
    bf16 autocast)."""
    out = {k: v.float() for k, v in out.items()}
    target = batch["action"].float()
    pred = torch.stack([out["steer"], out["throttle"], out["brake"]], dim=1)
    mask = batch.get("act_mask")
    mask = None if mask is None else mask.float()
    if iv_weight != 1.0:
        w = 1.0 + (iv_weight - 1.0) * batch["intervention"].float()
        mask = w if mask is None else mask * w
    l_act = _masked_mean(((pred - target[:, :3]) ** 2).mean(dim=1), mask)
    l_brk = _masked_mean(focal_terms(out["brake_logit"], batch["brake"]), mask)
    to_mask = batch.get("to_mask")
    l_to = _masked_mean(
        focal_terms(out["to_logit"], batch["intervention"], gamma=gamma_to),
        None if to_mask is None else to_mask.float(),
    )
    total = G_ACT * l_act + G_BRK * l_brk + G_TO * l_to
    return total, {
        "loss": total.detach(),
        "l_act": l_act.detach(),
        "l_brk": l_brk.detach(),
        "l_to": l_to.detach(),
    }
