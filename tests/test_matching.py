"""Tests of stdloc.localize.matching: cosine similarity, dual softmax, MNN, top-1."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from stdloc.localize.matching import (
    batched_mutual_nearest_neighbours,
    cosine_similarity,
    dual_softmax,
    dual_softmax_mutual_nearest_neighbours,
    mutual_nearest_neighbours,
    top1,
)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_cosine_similarity_values_and_batch() -> None:
    a = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 3.0]])
    b = torch.tensor([[2.0, 0.0], [-1.0, -1.0]])
    sim = cosine_similarity(a, b)
    s2 = 2 ** -0.5
    expected = torch.tensor([[1.0, -s2], [0.0, -s2], [s2, -1.0]])
    assert sim.shape == (3, 2)
    torch.testing.assert_close(sim, expected)
    # batched and pre-normalised
    A = F.normalize(torch.randn(4, 5, 8, generator=_gen()), dim=-1)
    B = F.normalize(torch.randn(4, 7, 8, generator=_gen(1)), dim=-1)
    S = cosine_similarity(A, B, normalized=True)
    assert S.shape == (4, 5, 7)
    torch.testing.assert_close(S[2], cosine_similarity(A[2], B[2]))
    with pytest.raises(ValueError, match="descriptor dimensions differ"):
        cosine_similarity(a, torch.zeros(2, 3))


def test_dual_softmax_is_product_of_softmaxes() -> None:
    sim = torch.randn(6, 9, generator=_gen())
    prob = dual_softmax(sim, 0.1)
    torch.testing.assert_close(prob, (sim / 0.1).softmax(1) * (sim / 0.1).softmax(0))
    assert (prob >= 0).all() and (prob <= 1).all()
    with pytest.raises(ValueError, match="temperature must be > 0"):
        dual_softmax(sim, 0.0)


def test_dual_softmax_masks() -> None:
    sim = torch.randn(3, 5, 4, generator=_gen(2))
    mask_a = torch.ones(3, 5, dtype=torch.bool)
    mask_a[0, 1] = False
    mask_b = torch.ones(3, 4, dtype=torch.bool)
    mask_b[1, :] = False  # a fully masked window: zeros, not NaN
    mask_b[2, 3] = False
    prob = dual_softmax(sim, 0.1, mask_a, mask_b)
    assert torch.isfinite(prob).all()
    assert (prob[0, 1] == 0).all() and (prob[1] == 0).all() and (prob[2, :, 3] == 0).all()
    # the unmasked entries equal a dual softmax over the unmasked sub-matrix
    sub = sim[2, :, :3] / 0.1
    torch.testing.assert_close(prob[2, :, :3], sub.softmax(1) * sub.softmax(0))


def test_mutual_nearest_neighbours_known_matrix() -> None:
    scores = torch.tensor([
        [0.9, 0.1, 0.0],
        [0.8, 0.2, 0.1],  # best column 0, but column 0 prefers row 0: not mutual
        [0.0, 0.3, 0.7],
        [0.0, 0.0, 0.0],  # all zero: never a match
    ])
    ia, ib = mutual_nearest_neighbours(scores)
    assert ia.tolist() == [0, 2] and ib.tolist() == [0, 2]
    ia, ib = mutual_nearest_neighbours(scores, threshold=0.8)
    assert ia.tolist() == [0] and ib.tolist() == [0]
    with pytest.raises(ValueError, match=r"scores must be \[N, M\]"):
        mutual_nearest_neighbours(scores[None])


def test_batched_mnn_equals_loop_and_handles_empty() -> None:
    scores = dual_softmax(torch.randn(5, 16, 12, generator=_gen(3)), 0.1)
    batch, ia, ib = batched_mutual_nearest_neighbours(scores, threshold=0.05)
    for b in range(5):
        ea, eb = mutual_nearest_neighbours(scores[b], threshold=0.05)
        assert ia[batch == b].tolist() == ea.tolist()
        assert ib[batch == b].tolist() == eb.tolist()
    for shape in ((0, 3, 3), (2, 0, 3), (2, 3, 0)):
        out = batched_mutual_nearest_neighbours(torch.zeros(shape))
        assert all(t.shape == (0,) and t.dtype == torch.long for t in out)


def test_mnn_matches_a_tied_column_once_to_its_first_row() -> None:
    scores = torch.tensor([[[0.5, 0.9, 0.1],
                            [0.2, 0.9, 0.3],  # ties row 0 for column 1: row 0 keeps it
                            [0.4, 0.1, 0.8]],
                           [[0.7, 0.7, 0.0],  # ties columns 0 and 1: its first, column 0
                            [0.7, 0.1, 0.2],  # ties row 0 for column 0: row 0 keeps it
                            [0.0, 0.2, 0.6]]])
    batch, ia, ib = batched_mutual_nearest_neighbours(scores)
    assert list(zip(batch.tolist(), ia.tolist(), ib.tolist(), strict=True)) == [
        (0, 0, 1), (0, 2, 2), (1, 0, 0), (1, 2, 2)]


def test_dual_softmax_mnn_recovers_permutation() -> None:
    a = F.normalize(torch.randn(200, 32, generator=_gen(4)), dim=-1)
    perm = torch.randperm(200, generator=_gen(5))
    b = F.normalize(a[perm] + 0.1 * torch.randn(200, 32, generator=_gen(6)), dim=-1)
    ia, ib = mutual_nearest_neighbours(dual_softmax(cosine_similarity(a, b), 0.1), 0.2)
    assert len(ia) >= 195
    assert (perm[ib] == ia).all()


def test_top1() -> None:
    scores = torch.tensor([[[0.1, 0.5, 0.2], [0.3, 0.0, -1.0]]])
    idx, score = top1(scores)
    assert idx.tolist() == [[1, 0]]
    torch.testing.assert_close(score, torch.tensor([[0.5, 0.3]]))
    with pytest.raises(ValueError, match="at least one column"):
        top1(torch.zeros(3, 0))


@pytest.mark.parametrize("threshold", [None, 0.05, 0.5])
@pytest.mark.parametrize("logit_bound", [None, 10.0, 100.0])
def test_fused_dual_softmax_mnn_equals_the_reference(threshold: float | None,
                                                     logit_bound: float | None) -> None:
    """The one-exp fused version gives exactly the matches of dual_softmax -> batched MNN,
    with masked rows / columns, fully masked matrices and correlated (matchable) windows;
    with or without the shift by the maxima (a bound of 10 skips it, 100 does not)."""
    g = _gen(7)
    B, N, M, D = 40, 64, 256, 32
    q = F.normalize(torch.randn(B, N, D, generator=g), dim=-1)
    r = torch.randn(B, M, D, generator=g)
    r[:, :N] = q + 0.3 * torch.randn(B, N, D, generator=g)  # true matches for every row
    logits = (q @ F.normalize(r, dim=-1).transpose(1, 2)) / 0.1  # [B, N, M]
    mask_a = torch.rand(B, N, generator=g) > 0.1
    mask_b = torch.rand(B, M, generator=g) > 0.3
    mask_a[0] = False  # no valid row
    mask_b[1] = False  # no valid column
    for ma, mb in ((None, None), (mask_a, None), (None, mask_b), (mask_a, mask_b)):
        ref = batched_mutual_nearest_neighbours(dual_softmax(logits, 1.0, ma, mb), threshold)
        out = dual_softmax_mutual_nearest_neighbours(logits, ma, mb, threshold,
                                                     logit_bound=logit_bound)
        assert len(ref[0]) > (100 if threshold is None else 20)
        for a, b in zip(ref, out, strict=True):
            assert torch.equal(a, b)
    assert not (out[0] <= 1).any()  # nothing matches in the fully masked matrices 0 and 1


def test_fused_dual_softmax_mnn_overwrite_and_shapes() -> None:
    logits = torch.randn(3, 8, 9, generator=_gen(2)) * 5
    kept = logits.clone()
    dual_softmax_mutual_nearest_neighbours(logits)
    assert torch.equal(logits, kept)  # not overwritten by default
    dual_softmax_mutual_nearest_neighbours(logits, overwrite=True)
    assert not torch.equal(logits, kept)
    for shape in ((0, 4, 4), (2, 0, 3), (2, 3, 0)):
        out = dual_softmax_mutual_nearest_neighbours(torch.zeros(shape))
        assert all(t.numel() == 0 for t in out)
    with pytest.raises(ValueError, match=r"\[B, N, M\]"):
        dual_softmax_mutual_nearest_neighbours(torch.zeros(4, 4))
