"""The Bayesian update: the KL term against its closed form (and torch.distributions), SGVB
recovering a conjugate posterior (the mean moves from the prior to the data as the data grows,
the spread shrinks), the latent expert scoring expert-like actions higher, the posterior saved
and verified with the checkpoint, uncertainty from the policy, and eq. 4 at P_to 0 and 1."""

import math

import numpy as np
import pytest
import torch

from trainer.bayes import BayesConfig, MeanField, adapted_names, kl_diag, mc_uncertainty, sgvb
from trainer.cvae import CvaeConfig, fit_cvae
from trainer.model import Mobc, MobcConfig


def test_kl_matches_its_closed_form():
    g = torch.Generator().manual_seed(0)
    mu, mu0 = torch.randn(50, generator=g), torch.randn(50, generator=g)
    sigma = torch.rand(50, generator=g) + 0.1
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu, sigma), torch.distributions.Normal(mu0, 0.3)
    ).sum()
    assert float(kl_diag(mu, sigma, mu0, 0.3)) == pytest.approx(float(ref), rel=1e-5)
    # By hand for one element: log(s0/s) + (s^2 + (m - m0)^2) / (2 s0^2) - 1/2.
    m, s, m0, s0 = 0.7, 0.2, -0.1, 0.5
    hand = math.log(s0 / s) + (s**2 + (m - m0) ** 2) / (2 * s0**2) - 0.5
    got = kl_diag(torch.tensor([m]), torch.tensor([s]), torch.tensor([m0]), s0)
    assert float(got) == pytest.approx(hand, rel=1e-6)
    assert float(kl_diag(mu, torch.full_like(mu, 0.3), mu, 0.3)) == pytest.approx(0.0, abs=1e-5)
    q = MeanField({"w": mu0.clone()}, 0.3)
    assert float(q.kl({"w": mu0}, 0.3).detach()) == pytest.approx(0.0, abs=1e-4)


def _linear_posterior(n: int, seed: int = 0):
    """Bayesian linear regression y = x . w + e (e ~ N(0, 0.5^2)), prior w ~ N(w0, 0.3^2):
    SGVB's answer and the exact (conjugate) posterior mean and spread."""
    rng = np.random.default_rng(seed)
    w_true, w0, s0, noise = np.array([1.5, -2.0]), np.zeros(2), 0.3, 0.5
    x = rng.normal(size=(n, 2))
    y = x @ w_true + rng.normal(scale=noise, size=n)
    X, Y = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)

    def loglik(theta, idx):
        pred = X[idx] @ theta["w"]
        return -0.5 * ((Y[idx] - pred) / noise) ** 2

    def batches():
        perm = torch.randperm(n)
        return [perm[i : i + 64] for i in range(0, n, 64)]

    torch.manual_seed(seed)
    steps = max(1, 3000 // max(1, math.ceil(n / 64)))
    mu, sigma, _ = sgvb({"w": torch.tensor(w0, dtype=torch.float32)}, loglik, batches, n,
                        prior_scale=s0, epochs=steps, lr=2e-2, seed=seed)  # fmt: skip
    prec = np.eye(2) / s0**2 + x.T @ x / noise**2
    cov = np.linalg.inv(prec)
    exact = cov @ (w0 / s0**2 + x.T @ y / noise**2)
    return mu["w"].numpy(), sigma["w"].numpy(), exact, np.sqrt(np.diag(cov)), w_true, w0


def test_posterior_moves_from_the_prior_to_the_data_as_the_data_grows():
    small = _linear_posterior(4)
    big = _linear_posterior(400)
    for mu, sigma, exact, sd, _, _ in (small, big):
        assert np.allclose(mu, exact, atol=0.15), (mu, exact)  # SGVB finds the posterior mean
        assert np.allclose(sigma, sd, rtol=0.5), (sigma, sd)  # ... and roughly its spread
    w_true, w0 = big[4], big[5]
    d_data = [np.linalg.norm(r[0] - w_true) for r in (small, big)]
    d_prior = [np.linalg.norm(r[0] - w0) for r in (small, big)]
    assert d_data[1] < d_data[0] and d_prior[1] > d_prior[0]
    assert big[1].max() < small[1].min()  # more data, less epistemic spread


@pytest.mark.slow
def test_latent_expert_scores_expert_actions_higher():
    g = torch.Generator().manual_seed(0)
    c = torch.randn(600, 8, generator=g)
    expert = torch.stack([torch.tanh(c[:, 0]), torch.sigmoid(c[:, 1]), 0.1 * torch.ones(600)], 1)
    vae, m = fit_cvae(c, expert, CvaeConfig(epochs=40, seed=0))
    assert m["recon_mae"] < 0.15 and m["pairs"] == 600
    wrong = expert.clone()
    wrong[:, 0] = -wrong[:, 0]  # steer the other way
    with torch.no_grad():
        good, bad = vae.log_likelihood(c, expert, k=4), vae.log_likelihood(c, wrong, k=4)
    assert float(good.mean()) > float(bad.mean()) + 1.0
    with pytest.raises(ValueError):
        CvaeConfig(z_dim=0)


def _tiny_model():
    torch.manual_seed(0)
    return Mobc(MobcConfig(d_model=32, layers=2, heads=2, image_hw=(36, 64))).eval()


@pytest.mark.slow
def test_posterior_round_trip_and_uncertainty(tmp_path):
    from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from trainer.policy import MobcPolicy

    m = _tiny_model()
    names = adapted_names(m)
    assert any(n.startswith("head_to.") for n in names)
    assert any(n.startswith("encoder.layers.1.") for n in names)
    assert not any(n.startswith(("encoder.layers.0.", "backbone", "motion")) for n in names)
    params = dict(m.named_parameters())
    post = {n: torch.full_like(params[n], 0.05) for n in names}
    man = save_checkpoint(m, tmp_path / "b", posterior_std=post)
    assert man["posterior"]["params"] == sorted(names)
    m2, _ = load_checkpoint(tmp_path / "b")
    assert set(m2.posterior_std) == set(names)
    rng = np.random.default_rng(0)
    views = tuple(rng.integers(0, 255, (144, 256, 3), dtype=np.uint8) for _ in range(3))
    motion = np.zeros(12, np.float32)
    a, p_to, unc = MobcPolicy(m2).act_arrays(views, motion, np.zeros(8, np.float32))
    assert unc is not None and unc > 0
    # The posterior adds an uncertainty; P_to stays the mean model's (the same weights).
    _, p_mean, _ = MobcPolicy(m).act_arrays(views, motion, np.zeros(8, np.float32))
    assert p_to == pytest.approx(p_mean, abs=1e-5) and 0.0 < p_to < 1.0
    _, _, none = MobcPolicy(_tiny_model()).act_arrays(views, motion, np.zeros(8, np.float32))
    assert none is None  # no posterior, no uncertainty
    # A wider posterior gives a larger uncertainty, on the same tokens.
    tok = torch.randn(4, 2 + 3 * m.cfg.window, 32)
    u1 = mc_uncertainty(m, post, tok, 16, torch.Generator().manual_seed(0))
    u2 = mc_uncertainty(m, {k: 4 * v for k, v in post.items()}, tok, 16,
                        torch.Generator().manual_seed(0))  # fmt: skip
    assert bool((u2 > u1).all())
    # The closed-form head estimate agrees with Monte-Carlo draws of the head's weights.
    from trainer.bayes import head_uncertainty

    heads = {k: v for k, v in post.items() if k.startswith("head_act.")}
    z = m.tail(tok)
    mc = mc_uncertainty(m, heads, tok, 4000, torch.Generator().manual_seed(1))
    assert torch.allclose(head_uncertainty(m, post, z), mc, rtol=0.1)
    # A tampered posterior is refused.
    p = tmp_path / "b.posterior.safetensors"
    p.write_bytes(p.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(CheckpointError, match="posterior"):
        load_checkpoint(tmp_path / "b")
    bad = {n: torch.zeros_like(params[n]) for n in names}
    with pytest.raises(CheckpointError, match="posterior"):
        save_checkpoint(m, tmp_path / "c", posterior_std=bad)


def test_arbitration_at_the_ends_of_p_to():
    from sim.hil.episode import blend
    from sim.world.control import Action

    pol, base = Action(0.4, 0.0, 0.7), Action(-0.2, 0.6, 0.0)
    assert blend(pol, base, 0.0) == base
    assert blend(pol, base, 1.0) == pol
    mid = blend(pol, base, 0.25)
    assert mid.steer == pytest.approx(0.25 * 0.4 + 0.75 * -0.2)


def test_head_covariance_uncertainty_matches_monte_carlo_and_round_trips(tmp_path):
    from trainer.bayes import head_laplace, head_uncertainty
    from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    m = _tiny_model()
    g = torch.Generator().manual_seed(0)
    z = torch.randn(200, 32, generator=g)
    acts = torch.rand(200, 3, generator=g) * torch.tensor([2.0, 1.0, 1.0]) - torch.tensor(
        [1.0, 0, 0]
    )
    cov, noise = head_laplace(m, z, acts, prior_scale=0.05)
    assert cov.shape == (3, 33, 33) and bool((noise > 0).all())
    assert torch.allclose(cov, cov.transpose(1, 2)) and bool((torch.linalg.eigvalsh(cov) > 0).all())
    # More data, tighter posterior; with none, the prior (0.05^2 on every weight).
    cov_more, _ = head_laplace(m, torch.cat([z, z]), torch.cat([acts, acts]), 0.05)
    assert bool(
        (torch.diagonal(cov_more, dim1=1, dim2=2) < torch.diagonal(cov, dim1=1, dim2=2)).all()
    )
    cov0, _ = head_laplace(m, z[:0], acts[:0], 0.05)
    assert torch.allclose(cov0, torch.eye(33).expand(3, 33, 33) * 0.05**2, atol=1e-9)
    # The closed form against draws of the head's [weight row, bias] from N(mean, C_k).
    zt = torch.randn(5, 32, generator=g)
    w = torch.cat([m.head_act.weight, m.head_act.bias[:, None]], 1).detach()  # (3, 33)
    draws = torch.stack([torch.distributions.MultivariateNormal(w[k], cov[k]).sample((20000,))
                         for k in range(3)], 1)  # (S, 3, 33)  # fmt: skip
    pre = torch.einsum("bi,ski->sbk", torch.cat([zt, torch.ones(5, 1)], 1), draws)
    out = torch.stack([torch.tanh(pre[..., 0]), torch.sigmoid(pre[..., 1]),
                       torch.sigmoid(pre[..., 2])], -1)  # fmt: skip
    mc = out.std(0).mean(1)
    post = {n: torch.full_like(p, 0.05) for n, p in m.named_parameters() if n in adapted_names(m)}
    assert torch.allclose(head_uncertainty(m, post, zt, cov), mc, rtol=0.1)
    # Saved beside the spreads, verified on load; a covariance of the wrong shape is refused.
    save_checkpoint(m, tmp_path / "c", posterior_std=post, head_covariance=cov)
    m2, man = load_checkpoint(tmp_path / "c")
    assert (
        torch.allclose(m2.head_covariance, cov)
        and "head_act:covariance" in man["posterior"]["params"]
    )
    assert set(m2.posterior_std) == set(post)  # the covariance is not a spread
    with pytest.raises(CheckpointError, match="covariance"):
        save_checkpoint(m, tmp_path / "d", posterior_std=post, head_covariance=cov[:, :5, :5])
    # Symmetric with a positive diagonal but indefinite: negative variances. Refused on save,
    # and on load even when the file and its manifest hash were rewritten to match.
    bad = cov.clone()
    bad[:, 0, 1] = bad[:, 1, 0] = 10 * float(bad.diagonal(dim1=1, dim2=2).max())
    with pytest.raises(CheckpointError, match="positive definite"):
        save_checkpoint(m, tmp_path / "e", posterior_std=post, head_covariance=bad)
    import hashlib
    import json

    from safetensors.torch import load_file, save_file

    pf = tmp_path / "c.posterior.safetensors"
    tensors = load_file(pf)
    tensors["head_act:covariance"] = bad.contiguous()
    save_file(tensors, pf)
    mf = tmp_path / "c.json"
    man = json.loads(mf.read_text())
    man["posterior"]["sha256"] = hashlib.sha256(pf.read_bytes()).hexdigest()
    mf.write_text(json.dumps(man))
    with pytest.raises(CheckpointError, match="positive definite"):
        load_checkpoint(tmp_path / "c")
    with pytest.raises(ValueError, match="finite"):
        BayesConfig(prior_scale=float("inf"))
