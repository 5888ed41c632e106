"""Proposals: slicing, weights, sampling from the mixture, devices."""

from __future__ import annotations

import pytest
import torch

from limbtorch.proposals import Proposals


def _proposals(b: int = 2, k: int = 4) -> Proposals:
    g = torch.Generator().manual_seed(0)
    limbs = ("head", "left_calf")
    pos = torch.randn(b, 2, k, 3, generator=g)
    axis = torch.nn.functional.normalize(torch.randn(b, 2, k, 3, generator=g), dim=-1)
    ratio = torch.sort(torch.randn(b, 2, k, generator=g) * 10, dim=-1, descending=True).values
    valid = torch.ones(b, 2, k, dtype=torch.bool)
    valid[0, 1] = False  # no proposal for the left calf in frame 0
    ratio = ratio.masked_fill(~valid, float("-inf"))
    idx = torch.arange(k).expand(b, 2, k).masked_fill(~valid, -1)
    return Proposals(limbs, pos, axis, torch.eye(3).expand(b, 2, k, 3, 3).clone(), ratio, idx, valid)


def test_weights_softmax_and_zero_when_invalid():
    p = _proposals()
    w = p.weights(temperature=5.0)
    assert torch.allclose(w[0, 0].sum(), torch.tensor(1.0)) and (w[0, 1] == 0).all()
    expected = torch.softmax(p.log_ratio[1, 0] / 5.0, -1)
    torch.testing.assert_close(w[1, 0], expected)
    assert not torch.isnan(w).any()


def test_sample_draws_near_proposals():
    p = _proposals()
    g = torch.Generator().manual_seed(1)
    s = p.sample(500, g, temperature=1e9, position_sigma_m=0.01, axis_kappa=1e4)
    assert s.position.shape == (2, 2, 500, 3) and s.valid.tolist() == [[True, False], [True, True]]
    centres = torch.gather(p.position, 2, s.component[..., None].expand(-1, -1, -1, 3))
    err = (s.position - centres).norm(dim=-1)[s.valid]
    assert err.mean() < 0.03 and torch.allclose(s.axis[s.valid].norm(dim=-1), torch.ones(()))
    assert (s.position[0, 1] == 0).all()
    # a flat temperature uses every component
    assert len(torch.unique(s.component[1, 0])) == 4


def test_sample_is_deterministic_under_generator():
    p = _proposals()
    a = p.sample(10, torch.Generator().manual_seed(3))
    b = p.sample(10, torch.Generator().manual_seed(3))
    assert torch.equal(a.position, b.position)


def test_best_select_getitem_to(device):
    p = _proposals().to(device)
    assert p.best().top_k == 1 and p[1].num_frames == 1 and p[-1].num_frames == 1
    assert p.select(["left_calf"]).limbs == ("left_calf",)
    assert p.to(dtype=torch.float64).position.dtype == torch.float64
    assert p.to(dtype=torch.float64).train_index.dtype == torch.int64


def test_bad_arguments():
    p = _proposals()
    with pytest.raises(ValueError, match="temperature"):
        p.weights(0.0)
    with pytest.raises(ValueError, match="n"):
        p.sample(0)
    with pytest.raises(ValueError, match="limb"):
        p.limb_index("tail")
    with pytest.raises(ValueError, match="axis"):
        Proposals(p.limbs, p.position, p.axis[..., :2], p.rotation, p.log_ratio, p.train_index, p.valid)


def test_review_findings_out_of_range_frames_and_nan_jitter():
    p = _proposals(b=2)
    assert p[-1].num_frames == 1 and torch.equal(p[-1].position, p[1].position)
    for bad in (5, -3, 2):
        with pytest.raises(IndexError, match="frames"):  # had returned B = 0
            p[bad]
    with pytest.raises(ValueError, match="position_sigma_m"):
        p.sample(3, position_sigma_m=float("nan"))
    with pytest.raises(ValueError, match="axis_kappa"):
        p.sample(3, axis_kappa=float("nan"))


def test_ranked_by_sorts_the_same_proposals_by_new_scores(device):
    p = _proposals(b=2, k=4).to(device)
    scores = p.log_ratio.clone()
    scores[0, 0] = torch.tensor([1.0, 3.0, 2.0, 3.0], device=device)  # a tie: the first of the two stays first
    got = p.ranked_by(scores)
    assert got.log_ratio[0, 0].tolist() == [3.0, 3.0, 2.0, 1.0]
    order = torch.tensor([1, 3, 2, 0], device=device)
    for name in ("position", "axis", "rotation", "train_index", "valid"):
        assert torch.equal(getattr(got, name)[0, 0], getattr(p, name)[0, 0][order]), name
        assert torch.equal(getattr(got, name)[:, 1], getattr(p, name)[:, 1]), name  # already in order
    assert got.log_ratio.device == p.log_ratio.device
    with pytest.raises(ValueError, match="scores"):
        p.ranked_by(scores[:, :, :2])
    with pytest.raises(ValueError, match="scores"):
        p.ranked_by(scores.double())
