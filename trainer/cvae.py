"""The latent expert model of the Bayesian update (paper section III-B-2, spec section 4): a
conditional VAE over the expert-corrected action.

* **Condition**: MOBC's state features for the frame, the current policy's action-token output
  (``Mobc.fuse``, d-dim), **detached** (our documented choice): the VAE scores actions in the
  state as the current policy perceives it, and fitting it never changes the policy.
* **Encoder** q(z | c, a): an MLP to the mean and log-variance of a ``z_dim``-dim Gaussian
  (default 4). **Decoder** p(a | c, z): an MLP to the mean of a Gaussian over the 3-d action
  [steer, throttle, brake] with a learned per-channel log standard deviation.
* **Training**: the ELBO, E_q[log p(a | c, z)] - KL(q(z | c, a) || N(0, I)), with AdamW, on
  the frames of D_EH whose action is a demonstration (the expert's D_Init frames and the human
  corrections of D_IA; ``act_mask`` = 1). :func:`fit_cvae` reports the reconstruction error
  and the KL.
* :meth:`LatentExpert.log_likelihood` scores how expert-like an action is in a state: an
  importance-weighted estimate of log p(a | c) with ``k`` samples from q (k = 1 is the ELBO, a
  lower bound). It is the likelihood p(D | theta) of the posterior update (``trainer.bayes``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

ACTION_DIM = 3


@dataclass(frozen=True)
class CvaeConfig:
    z_dim: int = 4
    hidden: int = 128
    epochs: int = 30
    lr: float = 1e-3
    batch_size: int = 256
    seed: int = 0

    def __post_init__(self) -> None:
        if not (1 <= self.z_dim <= 64 and self.hidden >= 8 and self.epochs >= 1):
            raise ValueError("z_dim must be in 1..64, hidden >= 8, epochs >= 1")
        if self.lr <= 0 or self.batch_size < 1:
            raise ValueError("lr must be > 0 and batch_size >= 1")


class LatentExpert(nn.Module):
    def __init__(self, cond_dim: int, cfg: CvaeConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or CvaeConfig()
        h, z = self.cfg.hidden, self.cfg.z_dim
        self.enc = nn.Sequential(
            nn.Linear(cond_dim + ACTION_DIM, h), nn.GELU(), nn.Linear(h, h), nn.GELU(),
            nn.Linear(h, 2 * z),
        )  # fmt: skip
        self.dec = nn.Sequential(
            nn.Linear(cond_dim + z, h), nn.GELU(), nn.Linear(h, h), nn.GELU(),
            nn.Linear(h, ACTION_DIM),
        )  # fmt: skip
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), math.log(0.2)))
        # Conditions are normalised with statistics of the training set (set by fit_cvae).
        self.register_buffer("c_mean", torch.zeros(cond_dim))
        self.register_buffer("c_std", torch.ones(cond_dim))

    def _c(self, c: torch.Tensor) -> torch.Tensor:
        return (c - self.c_mean) / self.c_std

    def encode(self, c: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, logvar = self.enc(torch.cat([self._c(c), a], 1)).chunk(2, dim=1)
        return mu, logvar.clamp(-10.0, 6.0)

    def _log_px(self, c: torch.Tensor, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        mean = self.dec(torch.cat([self._c(c), z], 1))
        log_std = self.log_std.clamp(-5.0, 2.0)
        return (
            -0.5 * ((a - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        ).sum(1)

    def elbo_terms(self, c: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample (reconstruction log-likelihood, KL) with one reparameterised sample."""
        mu, logvar = self.encode(c, a)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        kl = 0.5 * (mu**2 + logvar.exp() - 1.0 - logvar).sum(1)
        return self._log_px(c, z, a), kl

    def log_likelihood(self, c: torch.Tensor, a: torch.Tensor, k: int = 1) -> torch.Tensor:
        """log p(a | c) per sample, importance-weighted over ``k`` samples of q(z | c, a)
        (``k`` = 1: the ELBO). Differentiable in ``a`` (the Bayesian update needs that)."""
        mu, logvar = self.encode(c, a)
        std = (0.5 * logvar).exp()
        terms = []
        for _ in range(k):
            z = mu + torch.randn_like(mu) * std
            log_q = (-0.5 * ((z - mu) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)).sum(1)
            log_p = (-0.5 * z**2 - 0.5 * math.log(2 * math.pi)).sum(1)
            terms.append(self._log_px(c, z, a) + log_p - log_q)
        return torch.logsumexp(torch.stack(terms), 0) - math.log(k)


def fit_cvae(
    cond: torch.Tensor, actions: torch.Tensor, cfg: CvaeConfig | None = None
) -> tuple[LatentExpert, dict]:
    """Fit the latent expert on (condition, expert action) pairs; returns it (eval mode) and
    its final reconstruction error (mean absolute, on the posterior mean z) and KL."""
    cfg = cfg or CvaeConfig()
    if len(cond) != len(actions) or len(cond) < 2:
        raise ValueError("the latent expert needs at least two (state, action) pairs")
    g = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    m = LatentExpert(cond.shape[1], cfg)
    m.c_mean.copy_(cond.mean(0))
    m.c_std.copy_(cond.std(0).clamp(min=1e-3))
    opt = torch.optim.AdamW(m.parameters(), lr=cfg.lr, weight_decay=1e-4)
    n = len(cond)
    for _ in range(cfg.epochs):
        for idx in torch.randperm(n, generator=g).split(cfg.batch_size):
            rec, kl = m.elbo_terms(cond[idx], actions[idx])
            loss = -(rec - kl).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    m.eval()
    with torch.no_grad():
        mu, _ = m.encode(cond, actions)
        recon = m.dec(torch.cat([m._c(cond), mu], 1))
        rec, kl = m.elbo_terms(cond, actions)
    return m, {
        "recon_mae": float((recon - actions).abs().mean()),
        "recon_loglik": float(rec.mean()),
        "kl": float(kl.mean()),
        "pairs": n,
    }
