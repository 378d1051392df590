"""Bayesian adaptation of MOBC (paper section III-B-2, spec section 4): a stochastic-gradient
variational Bayes (SGVB) update of the policy's last layers, scored by the latent expert model.

* **Adapted parameters** (:func:`adapted_names`): the three heads, the final LayerNorm and the
  last Transformer layer (with ``no_transformer``, the MLP's last linear layer). The rest (the
  view backbone, the motion encoder, the first Transformer layers) stays fixed: its output, the
  tokens the last layer reads (``Mobc.body``), is computed once per sample and cached, so the
  update costs a few passes over a small tail network instead of the backbone.
* **Prior** p(theta): a mean-field Gaussian centred on the current policy's weights with
  standard deviation ``prior_scale`` (default 0.02) for every adapted weight.
* **Posterior** q(theta) = N(mu, diag(sigma^2)), mu initialised at the current weights,
  sigma = softplus(rho) initialised at ``init_scale`` (default: the prior's).
* **Likelihood** log p(D | theta): the latent expert's score (``trainer.cvae``,
  ``LatentExpert.log_likelihood``) of the actions the policy under a sampled theta produces in
  D_EH's states. The VAE's condition is the *current* policy's state feature, fixed, so the
  likelihood asks "is what theta does here what the expert would do", not "does theta agree
  with itself". The VAE says nothing about P_to, so the supervised MOBC loss (eq. 5) is added
  with weight ``supervised_weight`` (1.0): it trains the takeover head and keeps the action
  heads anchored on the demonstrations (without it the update drifts, documented in README).
* **SGVB**: reparameterised samples theta = mu + sigma * eps, loss per batch
  = -mean log p(a_theta | s) + supervised_weight * L_MOBC + KL(q || p) / N, with AdamW; the KL
  of two diagonal Gaussians in closed form (:func:`kl_diag`).
* **New policy**: theta_{t+1} = mu. sigma is the **posterior spread**: saved with the
  checkpoint (``<name>.posterior.safetensors``, its sha256 in the manifest).
* **Uncertainty**: the per-frame epistemic uncertainty is the mean standard deviation of
  [steer, throttle, brake] under the posterior. :func:`mc_uncertainty` estimates it with
  ``samples`` draws of every adapted weight of q through the tail (8 draws cost about 14 ms per
  frame on one core, mostly drawing 1.6M normals: bench/mobc_speed.py), too slow for the 15 Hz
  loop's budget. So ``MobcPolicy.act`` uses :func:`head_uncertainty`, the cheaper estimate:
  the action head's posterior, its pre-activation variance exact for a linear head and carried
  through tanh / sigmoid by the delta method, at the posterior mean of the rest (under 0.1 ms).
* **The action head's covariance** (:func:`head_laplace`): a mean-field posterior cannot say
  *which directions* of feature space the data covered (a weight's spread shrinks by how much
  its one input varied, not by where the inputs lay), so its uncertainty on a frame unlike
  D_EH's is the same as on D_EH's own (measured: a route nowhere in the data scored like the
  training routes). After SGVB the round therefore also computes the action head's full
  posterior covariance given the features at the posterior mean: the linearised Laplace (here
  conjugate) posterior of a linear-Gaussian head, precision_k = I / prior_scale^2 +
  sum_n g_nk^2 [z_n, 1][z_n, 1]^T / s_k^2 over D_EH's demonstrated frames (g the tanh /
  sigmoid slope, s_k^2 the head's residual variance on them), one (d+1) x (d+1) matrix per
  output. The same prior, the same data; the uncertainty it gives grows with a frame's
  distance from the span of the training features. Saved in the posterior file
  (:data:`HEAD_COVARIANCE`) and used by :func:`head_uncertainty` when present.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call

from trainer.cvae import CvaeConfig, LatentExpert, fit_cvae

HEAD_COVARIANCE = "head_act:covariance"
LABEL_KEYS = ("action", "brake", "intervention", "act_mask", "to_mask")
"""The labels :func:`cache_tokens` keeps beside the tokens (``storage.datasets`` items)."""
"""The posterior file's key for the action head's covariance, (3, d+1, d+1) (:func:`head_laplace`;
not a parameter name, so it never collides with a spread)."""
MIN_NOISE = 1e-2
"""Floor of the head's residual standard deviation (action units) in :func:`head_laplace`: a
head that fits its few demonstrations exactly must not claim infinite precision."""


@dataclass(frozen=True)
class BayesConfig:
    prior_scale: float = 0.02
    """Prior standard deviation of every adapted weight, around the current policy's."""
    init_scale: float | None = None
    """Initial posterior standard deviation (default: ``prior_scale``)."""
    epochs: int = 4
    lr: float = 3e-3
    batch_size: int = 64
    max_samples: int | None = 4000
    """Cap on the D_EH samples whose tokens are cached (evenly spread)."""
    supervised_weight: float = 1.0
    likelihood_samples: int = 1
    """Importance samples of the VAE's log-likelihood (1 = its ELBO)."""
    mc_samples: int = 8
    """Posterior samples per frame for the uncertainty."""
    seed: int = 0
    cvae: CvaeConfig = field(default_factory=CvaeConfig)

    def __post_init__(self) -> None:
        scales = (self.prior_scale, self.init_scale if self.init_scale is not None else 1.0)
        if not all(math.isfinite(s) and s > 0 for s in scales):
            raise ValueError("prior_scale and init_scale must be finite and > 0")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.mc_samples < 2:
            raise ValueError("epochs >= 1, batch_size >= 1, lr > 0 and mc_samples >= 2")
        if self.supervised_weight < 0 or self.likelihood_samples < 1:
            raise ValueError("supervised_weight >= 0 and likelihood_samples >= 1")


def adapted_names(model: nn.Module) -> list[str]:
    """The parameters the Bayesian update adapts (module docstring)."""
    cfg = model.cfg  # type: ignore[attr-defined]
    if cfg.no_transformer:
        last = f"mlp.{len(model.mlp) - 1}."  # type: ignore[attr-defined]
    else:
        last = f"encoder.layers.{cfg.layers - 1}."
    keep = ("head_act.", "head_brake.", "head_to.", "norm.", last)
    return [n for n, _ in model.named_parameters() if n.startswith(keep)]


def kl_diag(
    mu: torch.Tensor, sigma: torch.Tensor, mu0: torch.Tensor, sigma0: torch.Tensor | float
) -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(mu0, sigma0^2)) summed over elements, in closed form."""
    s0 = torch.as_tensor(sigma0, dtype=mu.dtype)
    return (torch.log(s0 / sigma) + (sigma**2 + (mu - mu0) ** 2) / (2 * s0**2) - 0.5).sum()


def _inv_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


class MeanField(nn.Module):
    """q(theta) = N(mu, diag(softplus(rho)^2)) over named tensors."""

    def __init__(self, init: dict[str, torch.Tensor], init_scale: float) -> None:
        super().__init__()
        self.names = list(init)
        self.mu = nn.ParameterList([nn.Parameter(init[n].detach().clone()) for n in self.names])
        r = _inv_softplus(init_scale)
        self.rho = nn.ParameterList([nn.Parameter(torch.full_like(init[n], r)) for n in self.names])

    def sigma(self) -> list[torch.Tensor]:
        return [F.softplus(r) for r in self.rho]

    def sample(self, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        out = {}
        for n, m, s in zip(self.names, self.mu, self.sigma(), strict=True):
            eps = torch.randn(m.shape, generator=generator, dtype=m.dtype)
            out[n] = m + s * eps
        return out

    def kl(self, prior: dict[str, torch.Tensor], prior_scale: float) -> torch.Tensor:
        return sum(
            kl_diag(m, s, prior[n], prior_scale)
            for n, m, s in zip(self.names, self.mu, self.sigma(), strict=True)
        )  # type: ignore[return-value]


def sgvb(
    prior: dict[str, torch.Tensor],
    loglik: Callable[[dict[str, torch.Tensor], object], torch.Tensor],
    batches: Callable[[], Iterable[object]],
    n_data: int,
    prior_scale: float,
    init_scale: float | None = None,
    epochs: int = 4,
    lr: float = 3e-3,
    seed: int = 0,
    stop: threading.Event | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], list[dict]]:
    """Maximise ELBO = E_q[log p(D | theta)] - KL(q || p) over a mean-field q, p = N(prior,
    prior_scale^2). ``loglik(theta, batch)`` gives the batch's per-sample log-likelihoods (plus
    any regulariser, as negative loss), ``batches()`` one epoch's batches, ``n_data`` the
    dataset size (the KL is shared across it). Returns (mu, sigma, per-epoch history)."""
    g = torch.Generator().manual_seed(seed)
    q = MeanField(prior, init_scale or prior_scale)
    # The spreads get a 10x learning rate: rho starts at the prior's scale and must travel
    # several units (sigma 0.02 -> 0.002 is rho -3.9 -> -6.2) in a round's few hundred steps;
    # at the means' rate the posterior spread never leaves the prior (measured).
    opt = torch.optim.AdamW(
        [{"params": list(q.mu), "lr": lr}, {"params": list(q.rho), "lr": 10 * lr}],
        weight_decay=0.0,
    )
    history = []
    for epoch in range(epochs):
        tot = {"nll": 0.0, "kl": 0.0}
        nb = 0
        for b in batches():
            if stop is not None and stop.is_set():
                from trainer.train import RoundStopped

                raise RoundStopped(f"stopped in Bayesian epoch {epoch + 1} of {epochs}")
            theta = q.sample(g)
            ll = loglik(theta, b)
            kl = q.kl(prior, prior_scale)
            loss = -ll.mean() + kl / max(n_data, 1)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot["nll"] += float(-ll.detach().mean())
            tot["kl"] += float(kl.detach())
            nb += 1
        row = {"epoch": epoch + 1, "epochs": epochs, **{k: v / max(nb, 1) for k, v in tot.items()}}
        row["sigma_mean"] = float(torch.cat([s.detach().flatten() for s in q.sigma()]).mean())
        history.append(row)
        if on_epoch is not None:
            on_epoch(dict(row))
    mu = {n: m.detach().clone() for n, m in zip(q.names, q.mu, strict=True)}
    sigma = {n: s.detach().clone() for n, s in zip(q.names, q.sigma(), strict=True)}
    return mu, sigma, history


class _TailHeads(nn.Module):
    """MOBC's tail and heads, for ``functional_call`` with sampled adapted weights."""

    def __init__(self, m: nn.Module) -> None:
        super().__init__()
        self.m = m

    def forward(self, tok: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.m.heads(self.m.tail(tok))  # type: ignore[operator]


def tail_heads(model: nn.Module, theta: dict[str, torch.Tensor], tok: torch.Tensor) -> dict:
    """The heads on cached tokens, with the adapted weights ``theta`` (names as in MOBC)."""
    return functional_call(_TailHeads(model), {f"m.{k}": v for k, v in theta.items()}, (tok,))


def _action(out: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.stack([out["steer"], out["throttle"], out["brake"]], dim=1)


@torch.no_grad()
def cache_tokens(
    model: nn.Module, dataset, max_samples: int | None, batch_size: int = 32,
    extra: tuple[str, ...] = (),
) -> dict:  # fmt: skip
    """Run the fixed part of MOBC once over ``dataset`` (FrameWindowDataset items): the tokens
    the tail reads, the current policy's state feature (the VAE's condition), the labels and
    the ``extra`` item keys (e.g. ``episode``)."""
    from torch.utils.data import DataLoader, Subset

    n = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    idx = torch.linspace(0, len(dataset) - 1, n).long().tolist() if n else []
    keys = (*LABEL_KEYS, *extra)
    out: dict[str, list[torch.Tensor]] = {k: [] for k in ("tokens", "cond", *keys)}
    model.eval()
    for b in DataLoader(Subset(dataset, idx), batch_size=batch_size):
        images, motion = b["images"], b["motion"]
        B, T = images.shape[:2]
        v = model.encode_views(images.reshape(B * T * 3, *images.shape[-3:])).reshape(B, T, 3, -1)
        tok = model.body(v, model.encode_motion(motion), b.get("targets"))
        out["tokens"].append(tok.float())
        out["cond"].append(model.tail(tok).float())
        for k in LABEL_KEYS:  # a dataset without to_mask trains P_to on every frame
            out[k].append(b[k].float() if k in b else torch.ones(B))
        for k in extra:
            out[k].append(b[k])
    if not out["tokens"]:
        raise ValueError("the Bayesian update needs samples")
    return {k: torch.cat(v) for k, v in out.items()}


def bayes_update(
    model: nn.Module,
    train_ds,
    cfg: BayesConfig | None = None,
    stop: threading.Event | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> tuple[nn.Module, dict[str, torch.Tensor], dict]:
    """One Bayesian round on ``train_ds`` (D_EH samples): fit the latent expert, run SGVB on
    the adapted weights; returns the policy at the posterior mean (with ``posterior_std``
    attached), the posterior standard deviations and metrics."""
    from trainer.losses import mobc_loss

    cfg = cfg or BayesConfig()
    torch.manual_seed(cfg.seed)
    model.eval()  # dropout off: the weight noise is the posterior's
    cache = cache_tokens(model, train_ds, cfg.max_samples)
    demo = cache["act_mask"] > 0.5
    if int(demo.sum()) < 2:
        raise ValueError("the latent expert needs at least two demonstrated frames in D_EH")
    vae, vae_metrics = fit_cvae(cache["cond"][demo], cache["action"][demo], cfg.cvae)
    for p in vae.parameters():
        p.requires_grad_(False)
    names = adapted_names(model)
    params = dict(model.named_parameters())
    prior = {n: params[n].detach().clone() for n in names}
    for p in model.parameters():
        p.requires_grad_(False)
    n = len(cache["tokens"])
    g = torch.Generator().manual_seed(cfg.seed + 1)

    def batches():
        perm = torch.randperm(n, generator=g)
        return [perm[i : i + cfg.batch_size] for i in range(0, n, cfg.batch_size)]

    def loglik(theta: dict[str, torch.Tensor], idx: torch.Tensor) -> torch.Tensor:
        out = tail_heads(model, theta, cache["tokens"][idx])
        ll = vae.log_likelihood(cache["cond"][idx], _action(out), k=cfg.likelihood_samples)
        if cfg.supervised_weight:
            batch = {k: cache[k][idx] for k in LABEL_KEYS}
            sup, _ = mobc_loss(out, batch)
            ll = ll - cfg.supervised_weight * sup
        return ll

    try:
        mu, sigma, history = sgvb(prior, loglik, batches, n, cfg.prior_scale, cfg.init_scale,
                                  cfg.epochs, cfg.lr, cfg.seed, stop, on_epoch)  # fmt: skip
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    with torch.no_grad():
        for k, v in mu.items():
            params[k].copy_(v)
    model.posterior_std = sigma  # type: ignore[assignment]
    with torch.no_grad():  # eq. 5's parts at the posterior mean, over the cached samples
        out = tail_heads(model, mu, cache["tokens"])
        _, parts = mobc_loss(out, {k: cache[k] for k in LABEL_KEYS})
        z = model.tail(cache["tokens"])  # type: ignore[operator]
    cov, noise = head_laplace(model, z[demo], cache["action"][demo], cfg.prior_scale)
    model.head_covariance = cov  # type: ignore[assignment]
    moved = float(
        torch.sqrt(sum(((mu[k] - prior[k]) ** 2).sum() for k in names))
        / torch.sqrt(sum((prior[k] ** 2).sum() for k in names))
    )
    metrics = {
        "mode": "bayes", "adapted": names, "adapted_params": sum(prior[k].numel() for k in names),
        "samples": n, "cvae": vae_metrics, "history": history, "relative_change": moved,
        "prior_scale": cfg.prior_scale, "mc_samples": cfg.mc_samples,
        "sigma_mean": history[-1]["sigma_mean"] if history else None,
        "head_noise_std": [round(float(v), 5) for v in noise],
        "final_parts": {k: float(v) for k, v in parts.items()},
    }  # fmt: skip
    return model, sigma, metrics


@torch.no_grad()
def mc_uncertainty(
    model: nn.Module,
    posterior_std: dict[str, torch.Tensor],
    tok: torch.Tensor,
    samples: int = 8,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Per-sample epistemic uncertainty (B,): the mean standard deviation of [steer, throttle,
    brake] over ``samples`` draws of the adapted weights from the posterior (mean = the
    model's weights, spread ``posterior_std``)."""
    params = dict(model.named_parameters())
    B = tok.shape[0]
    acts = []
    for _ in range(samples):
        theta = {
            k: params[k] + s * torch.randn(s.shape, generator=generator, dtype=s.dtype)
            for k, s in posterior_std.items()
        }
        acts.append(_action(tail_heads(model, theta, tok)))
    a = torch.stack(acts)  # (samples, B, 3)
    return a.std(0).mean(1).reshape(B)


def _slopes(pre: torch.Tensor) -> torch.Tensor:
    """d action / d pre-activation of the action head (tanh, sigmoid, sigmoid), (B, 3)."""
    return torch.stack(
        [1 - torch.tanh(pre[:, 0]) ** 2,
         torch.sigmoid(pre[:, 1]) * (1 - torch.sigmoid(pre[:, 1])),
         torch.sigmoid(pre[:, 2]) * (1 - torch.sigmoid(pre[:, 2]))], 1)  # fmt: skip


@torch.no_grad()
def head_laplace(
    model: nn.Module, z: torch.Tensor, actions: torch.Tensor, prior_scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The action head's posterior covariance given features ``z`` (N, d) of demonstrated
    frames and their ``actions`` (N, 3), prior N(current, prior_scale^2 I) (module docstring).
    Returns (covariance (3, d+1, d+1) over [weight row, bias], residual std (3,))."""
    z = z.float()
    pre = model.head_act(z).float()  # type: ignore[operator]
    act = torch.stack(
        [torch.tanh(pre[:, 0]), torch.sigmoid(pre[:, 1]), torch.sigmoid(pre[:, 2])], 1
    )
    if len(z):
        noise = (act - actions.float()).pow(2).mean(0).sqrt().clamp_min(MIN_NOISE)  # (3,)
    else:  # no data: the prior (the noise then scales nothing)
        noise = torch.full((3,), MIN_NOISE)
    z1 = torch.cat([z, torch.ones(len(z), 1)], 1).double()
    g = _slopes(pre).double()
    eye = torch.eye(z1.shape[1], dtype=torch.float64) / prior_scale**2
    covs = []
    for k in range(3):
        j = g[:, k : k + 1] * z1
        prec = eye + j.T @ j / float(noise[k]) ** 2
        try:
            covs.append(torch.cholesky_inverse(torch.linalg.cholesky(prec)))
        except torch.linalg.LinAlgError as e:  # non-finite features: say so, not a traceback
            raise ValueError(f"the action head's posterior precision is singular: {e}") from None
    cov = torch.stack(covs)
    return (0.5 * (cov + cov.transpose(1, 2))).float(), noise


@torch.no_grad()
def head_uncertainty(
    model: nn.Module,
    posterior_std: dict[str, torch.Tensor],
    z: torch.Tensor,
    covariance: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample epistemic uncertainty (B,) from the action head's posterior, in closed form
    (module docstring): ``z`` is the tail's output (B, d). With the head's full ``covariance``
    (:func:`head_laplace`) the pre-activation variance is [z, 1]^T C_k [z, 1]; without it, the
    mean-field spreads' sum_j z_j^2 sigma_kj^2 + sigma_kb^2."""
    pre = model.head_act(z).float()  # type: ignore[operator]
    if covariance is not None:
        # In float64: the covariance's eigenvalues span ~1e6, and the quadratic form of
        # well-covered directions cancels to noise in float32 (3 x 129 x 129: no cost).
        z1 = torch.cat([z.double(), torch.ones(len(z), 1, dtype=torch.float64)], 1)
        var = torch.einsum("bi,kij,bj->bk", z1, covariance.double(), z1)
        return (_slopes(pre) * var.clamp_min(0).sqrt().float()).mean(1)
    sw, sb = posterior_std.get("head_act.weight"), posterior_std.get("head_act.bias")
    if sw is None or sb is None:
        raise ValueError("the posterior has no spread for the action head")
    std_pre = torch.sqrt((z.float() ** 2) @ (sw.float() ** 2).T + sb.float() ** 2)  # (B, 3)
    return (_slopes(pre) * std_pre).mean(1)


__all__ = [
    "HEAD_COVARIANCE",
    "head_laplace",
    "head_uncertainty",
    "BayesConfig",
    "LatentExpert",
    "MeanField",
    "adapted_names",
    "bayes_update",
    "cache_tokens",
    "kl_diag",
    "mc_uncertainty",
    "sgvb",
    "tail_heads",
]
