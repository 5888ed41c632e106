"""EigenModel: PCA fit, DIFS/DFFS, rho and log-likelihood against float64 numpy references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from limbtorch.eigen import EigenBank, EigenModel, RatioBank, log_likelihood_ratio


def _data(n: int = 200, d: int = 12, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(d, d, generator=g, dtype=torch.float64) * torch.logspace(0, -2, d, dtype=torch.float64)
    return torch.randn(n, d, generator=g, dtype=torch.float64) @ mix.T + 3.0


def _numpy_log_likelihood(x: np.ndarray, data: np.ndarray, m: int) -> np.ndarray:
    """PAPER.md's formula, written out in float64 numpy from an eigendecomposition of the covariance."""
    mu = data.mean(0)
    cov = np.cov(data, rowvar=False)
    lam, phi = np.linalg.eigh(cov)
    lam, phi = lam[::-1], phi[:, ::-1]
    d = data.shape[1]
    rho = lam[m:].sum() / (d - m)
    xc = x - mu
    y = xc @ phi[:, :m]
    difs = (y**2 / lam[:m]).sum(-1)
    eps2 = (xc**2).sum(-1) - (y**2).sum(-1)
    return (-0.5 * (difs + eps2 / rho) - 0.5 * np.log(lam[:m]).sum() - 0.5 * (d - m) * np.log(rho)
            - 0.5 * d * np.log(2 * np.pi))


def test_log_likelihood_matches_numpy_reference():
    data = _data()
    model = EigenModel.fit(data, explained_variance=0.8)
    x = _data(n=30, seed=1)
    expected = _numpy_log_likelihood(x.numpy(), data.numpy(), model.num_components)
    np.testing.assert_allclose(model.log_likelihood(x).numpy(), expected, rtol=1e-9, atol=1e-8)


def test_full_rank_reduces_to_exact_gaussian():
    # With M = D - 1, rho is the last eigenvalue, so DIFS + DFFS / rho is the exact Mahalanobis distance under
    # the sample covariance and log P is the exact multivariate normal log density.
    data = _data(d=6)
    model = EigenModel.fit(data, explained_variance=1.0)
    assert model.num_components == 5
    x = _data(n=20, d=6, seed=2)
    mu, cov = data.mean(0), torch.cov(data.T)
    diff = x - mu
    maha = (diff @ torch.linalg.inv(cov) * diff).sum(-1)
    difs, dffs = model.distances(x)
    torch.testing.assert_close(difs + dffs / model.rho, maha, rtol=1e-9, atol=1e-9)
    exact = torch.distributions.MultivariateNormal(mu, cov).log_prob(x)
    torch.testing.assert_close(model.log_likelihood(x), exact, rtol=1e-9, atol=1e-9)


def test_components_by_explained_variance():
    data = _data()
    lam = torch.linalg.eigvalsh(torch.cov(data.T)).flip(0)
    share = torch.cumsum(lam, 0) / lam.sum()
    for target in (0.5, 0.8, 0.95):
        m = EigenModel.fit(data, explained_variance=target).num_components
        assert share[m - 1] >= target - 1e-12 and (m == 1 or share[m - 2] < target)


def test_rho_counts_zero_eigenvalues():
    # N = 5 samples in D = 40: 36 eigenvalues are exactly zero and must enter rho's denominator.
    data = _data(n=5, d=40)
    model = EigenModel.fit(data, explained_variance=0.5)
    lam = torch.linalg.svdvals(data - data.mean(0)).square() / 4
    expected = lam[model.num_components :].sum() / (40 - model.num_components)
    torch.testing.assert_close(model.rho, expected)


def test_ratio_prefers_own_class():
    limb, other = _data(seed=0), _data(seed=5) + 2.0
    ratio = log_likelihood_ratio(torch.cat([limb[:10], other[:10]]), EigenModel.fit(limb), EigenModel.fit(other))
    assert (ratio[:10] > 0).all() and (ratio[10:] < 0).all()


def test_float32_and_state_roundtrip():
    data = _data().float()
    model = EigenModel.fit(data)
    assert model.mean.dtype == torch.float32
    again = EigenModel.from_state_dict(model.state_dict())
    torch.testing.assert_close(again.log_likelihood(data), model.log_likelihood(data))
    assert torch.isfinite(model.to(dtype=torch.float64).log_likelihood(data.double())).all()


def test_gradcheck_log_likelihood():
    model = EigenModel.fit(_data(d=5))
    x = _data(n=3, d=5, seed=3).requires_grad_()
    assert torch.autograd.gradcheck(model.log_likelihood, (x,))


@pytest.mark.parametrize(("data", "match"), [
    (torch.zeros(1, 4), "at least 2"),
    (torch.zeros(4), "data"),
    (torch.ones(5, 3), "identical"),
    (torch.full((5, 3), math.nan), "finite"),
])
def test_fit_rejects_bad_data(data, match):
    with pytest.raises(ValueError, match=match):
        EigenModel.fit(data)


def test_bad_arguments():
    with pytest.raises(TypeError, match="data"):
        EigenModel.fit(torch.ones(5, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="explained_variance"):
        EigenModel.fit(_data(), explained_variance=1.5)
    with pytest.raises(ValueError, match="x"):
        EigenModel.fit(_data()).log_likelihood(torch.zeros(3, 5, dtype=torch.float64))


def test_bank_equals_separate_models():
    models = [EigenModel.fit(_data(seed=s), explained_variance=v) for s, v in ((0, 0.5), (1, 0.8), (2, 0.95))]
    assert len({m.num_components for m in models}) > 1
    bank = EigenBank.stack(models)
    x = torch.stack([_data(n=7, seed=10 + i) for i in range(3)])[None]  # (1, L=3, N=7, D)
    joint = bank.log_likelihood(x)
    for i, m in enumerate(models):
        torch.testing.assert_close(joint[0, i], m.log_likelihood(x[0, i]))
    with pytest.raises(ValueError, match="x"):
        bank.log_likelihood(x[:, :2])
    with pytest.raises(ValueError, match="models"):
        EigenBank.stack([models[0], EigenModel.fit(_data(d=5))])


def test_ratio_bank_equals_difference_of_models():
    limbs = [EigenModel.fit(_data(seed=s), explained_variance=v) for s, v in ((0, 0.5), (1, 0.8))]
    bgs = [EigenModel.fit(_data(seed=s) * 2 - 1, explained_variance=v) for s, v in ((3, 0.9), (4, 0.6))]
    bank = RatioBank.pair(EigenBank.stack(limbs), EigenBank.stack(bgs))
    x = torch.stack([_data(n=7, seed=10 + i) for i in range(2)])[None]  # (1, L=2, N=7, D)
    ratio = bank.log_ratio(x)
    for i in range(2):
        torch.testing.assert_close(ratio[0, i], limbs[i].log_likelihood(x[0, i]) - bgs[i].log_likelihood(x[0, i]))
    with pytest.raises(ValueError, match="background"):
        RatioBank.pair(EigenBank.stack(limbs), EigenBank.stack(bgs[:1]))


def test_ratio_bank_views_blocks_and_gradients():
    limbs = [EigenModel.fit(_data(seed=s), explained_variance=v) for s, v in ((0, 0.5), (1, 0.8))]
    bgs = [EigenModel.fit(_data(seed=s) * 2 - 1, explained_variance=v) for s, v in ((3, 0.9), (4, 0.6))]
    bank = RatioBank.pair(EigenBank.stack(limbs), EigenBank.stack(bgs))
    x = torch.stack([_data(n=5, seed=20 + i) for i in range(2)])[None]  # (1, L=2, N=5, D)
    d = x.shape[-1]
    for p in (q for q in (2, 3, 4) if d % q == 0):  # D split in P blocks, stored block-major
        blocks = x.reshape(*x.shape[:-1], p, d // p).movedim(-2, 0).contiguous()  # (P, 1, L, N, D / P)
        torch.testing.assert_close(bank.log_ratio_views(blocks), bank.log_ratio(x))
    with pytest.raises(ValueError, match="views"):
        bank.log_ratio_views(x[None, ..., :-1])
    xg = x.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda v: bank.log_ratio(v), (xg,))
    # the projections are squared in place only without autograd: both paths give the same values
    blocks = x.reshape(*x.shape[:-1], 2, d // 2).movedim(-2, 0).contiguous()
    tracked = blocks.clone().requires_grad_()
    assert torch.equal(bank.log_ratio_views(tracked).detach(), bank.log_ratio_views(blocks))
    assert torch.autograd.gradcheck(lambda v: bank.log_ratio_views(v), (tracked,))


def test_ratio_bank_passes_over_the_lead_dimension_give_the_same_values(monkeypatch):
    # On the CPU a large batch is scored in passes over its first lead dimension (the cache): bit for bit the same.
    import limbtorch.eigen as eigen

    limbs = [EigenModel.fit(_data(seed=s), explained_variance=v) for s, v in ((0, 0.5), (1, 0.8))]
    bgs = [EigenModel.fit(_data(seed=s) * 2 - 1, explained_variance=v) for s, v in ((3, 0.9), (4, 0.6))]
    bank = RatioBank.pair(EigenBank.stack(limbs), EigenBank.stack(bgs))
    x = torch.stack([torch.stack([_data(n=9, seed=30 + 2 * j + i) for i in range(2)]) for j in range(5)])[None]
    whole = bank.log_ratio_views(x)  # (1, 5, L=2, N=9, D): lead (5,), one pass at the default bound
    monkeypatch.setattr(eigen, "_CPU_SCORE_VALUES", 2 * 9 * bank.weights.shape[2])  # one lead entry per pass
    assert torch.equal(bank.log_ratio_views(x), whole) and whole.shape == (5, 2, 9)


def test_review_findings_model_values_and_fit_arguments():
    import math

    from limbtorch.eigen import EigenModel

    g = torch.Generator().manual_seed(0)
    model = EigenModel.fit(torch.randn(40, 6, generator=g, dtype=torch.float64), max_components=3)
    state = model.state_dict()
    for key, value in (("basis", state["basis"][:5]), ("eigenvalues", -state["eigenvalues"]),
                       ("rho", state["rho"].repeat(2)), ("mean", state["mean"].tolist()),
                       ("mean", torch.full_like(state["mean"], math.nan))):
        with pytest.raises((ValueError, TypeError), match=key):  # had loaded, then given NaN or broadcast
            EigenModel.from_state_dict({**state, key: value})
    data = torch.randn(40, 6, generator=g, dtype=torch.float64)
    for bad in (0, -3, 2.7, True):
        with pytest.raises(ValueError, match="max_components"):  # had become 1, 1, 2, 1
            EigenModel.fit(data, max_components=bad)
    with pytest.raises(ValueError, match="explained_variance"):
        EigenModel.fit(data, explained_variance="0.5")


def _numpy_marginal(model: EigenModel, x: np.ndarray, observed: np.ndarray) -> float:
    """log N(x_O; mu_O, C_OO) with the full D x D covariance C = Phi (Lambda - rho) Phi^T + rho I, float64 numpy."""
    phi, lam = model.basis.double().numpy(), model.eigenvalues.double().numpy()
    rho, mu = float(model.rho), model.mean.double().numpy()
    cov = phi @ np.diag(lam - rho) @ phi.T + rho * np.eye(phi.shape[0])
    rows = np.repeat(observed, phi.shape[0] // observed.shape[0])
    c, d = cov[np.ix_(rows, rows)], x[rows] - mu[rows]
    sign, logdet = np.linalg.slogdet(c)
    assert sign > 0
    return float(-0.5 * (d @ np.linalg.solve(c, d) + logdet + rows.sum() * np.log(2 * np.pi)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_marginal_log_likelihood_matches_a_numpy_gaussian(seed: int) -> None:
    # Random PPCA models (V = 4 views of 6 entries, M = 5) and every view pattern: the Woodbury form against the
    # D x D Gaussian restricted to the observed rows.
    g = torch.Generator().manual_seed(seed)
    views, per_view = 4, 6
    data = torch.randn(200, views * per_view, generator=g, dtype=torch.float64) @ torch.randn(
        views * per_view, views * per_view, generator=g, dtype=torch.float64)
    model = EigenModel.fit(data, max_components=5, explained_variance=1.0)
    patterns = torch.tensor([[(p >> v) & 1 for v in range(views)] for p in range(1, 2 ** views)], dtype=torch.bool)
    x = torch.randn(patterns.shape[0], views * per_view, generator=g, dtype=torch.float64) * 3
    got = model.marginal_log_likelihood(x, patterns)  # (15,)
    want = [_numpy_marginal(model, x[i].numpy(), patterns[i].numpy()) for i in range(patterns.shape[0])]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-9, atol=1e-9)
    everything = torch.ones(3, views, dtype=torch.bool)
    torch.testing.assert_close(model.marginal_log_likelihood(x[:3], everything), model.log_likelihood(x[:3]),
                               rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="observed"):
        model.marginal_log_likelihood(x[:1], torch.zeros(1, views, dtype=torch.bool))
    with pytest.raises(ValueError, match="observed"):
        model.marginal_log_likelihood(x[:1], torch.ones(1, 5, dtype=torch.bool))  # 5 does not divide 24
    with pytest.raises(ValueError, match="observed"):
        model.marginal_log_likelihood(x[:1], torch.ones(1, views))
