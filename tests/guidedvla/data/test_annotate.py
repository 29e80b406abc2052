"""Factor annotation: area-weighted patch coverage, unlabelled views, soft skill labels, normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from guidedvla.data import annotate
from guidedvla.errors import UserError


def test_coverage_at_integer_scale_is_the_mean_of_each_patch():
    mask = np.zeros((4, 4), dtype=np.uint8)
    mask[0, 0] = mask[0, 1] = mask[1, 0] = 1  # 3 of the 4 pixels of patch 0
    mask[3, 3] = 1  # 1 of 4 of patch 3
    np.testing.assert_allclose(annotate.patch_coverage(mask, image_size=4, patch_size=2), [0.75, 0, 0, 0.25])
    # upsampled 2x to the model: the same source pixels, so the same coverage per patch
    np.testing.assert_allclose(annotate.patch_coverage(mask, image_size=8, patch_size=4), [0.75, 0, 0, 0.25])


def test_coverage_at_non_integer_scale_is_area_weighted():
    # a 3x3 source shown at 4x4 with 2x2 patches: each patch spans 1.5 x 1.5 source pixels (area 2.25)
    corner = np.zeros((3, 3), dtype=bool)
    corner[0, 0] = True  # wholly inside patch 0
    np.testing.assert_allclose(annotate.patch_coverage(corner, 4, 2), [1 / 2.25, 0, 0, 0], atol=1e-7)
    centre = np.zeros((3, 3), dtype=bool)
    centre[1, 1] = True  # split into four 0.5 x 0.5 quarters, one per patch
    np.testing.assert_allclose(annotate.patch_coverage(centre, 4, 2), [0.25 / 2.25] * 4, atol=1e-7)


def test_coverage_equals_block_means_of_an_exactly_upsampled_mask():
    # 100 px shown at 112 px with 14 px patches: every patch spans 12.5 source px, i.e. 25 px at 2x
    mask = np.random.default_rng(0).random((100, 100)) > 0.7
    up = np.kron(mask, np.ones((2, 2)))
    blocks = up.reshape(8, 25, 8, 25).mean((1, 3)).reshape(-1)
    np.testing.assert_allclose(annotate.patch_coverage(mask, 112, 14), blocks, atol=1e-6)


def test_padding_counts_as_background():
    # a 2x4 source in a 4x4 model image with resize-with-pad: one padding row above and below
    full = np.ones((2, 4), dtype=np.uint8)
    geometry = annotate.resize_geometry(2, 4, 4, pad=True)
    assert (geometry.resized_hw, geometry.offset_y, geometry.offset_x) == ((2, 4), 1, 0)
    np.testing.assert_allclose(annotate.patch_coverage(full, 4, 2, pad=True), [0.5] * 4)


def test_target_is_coverage_at_least_tau():
    coverage = np.array([[0.5, 0.49, 1.0, 0.0]])
    target, valid = annotate.object_targets(coverage, tau=0.5)
    assert target.tolist() == [[True, False, True, False]] and valid.tolist() == [True]


def test_exactly_tau_survives_float_rounding():
    # 96 px at 112 with 14 px patches: 12 source px per patch; the left 6 columns are exactly half of it
    mask = np.zeros((96, 96), dtype=np.uint8)
    mask[:12, :6] = 1
    target, valid = annotate.object_targets(annotate.patch_coverage(mask, 112, 14)[None], tau=0.5)
    assert target[0].nonzero()[0].tolist() == [0] and valid[0]


def test_view_with_empty_mask_is_unlabelled_not_a_zero_target():
    coverage = np.stack([annotate.patch_coverage(np.zeros((8, 8)), 8, 4), np.array([1.0, 0, 0, 0])])
    target, valid = annotate.object_targets(coverage, labelled=np.array([True, True]))
    assert valid.tolist() == [False, True]
    # a view without a mask feature is unlabelled even if its coverage row is filled
    _, valid = annotate.object_targets(coverage, labelled=np.array([True, False]))
    assert valid.tolist() == [False, False]


def test_mask_smaller_than_tau_of_any_patch_is_unlabelled():
    # paper appendix: a view/frame with sum_p m_p = 0 is unlabelled
    mask = np.zeros((8, 8), dtype=np.uint8)
    mask[0, 0] = 1  # 1/16 of a patch
    target, valid = annotate.object_targets(annotate.patch_coverage(mask, 8, 4)[None])
    assert not valid[0] and not target.any()


def test_soft_skill_label_is_the_histogram_over_the_chunk():
    ids = np.array([0, 0, 1, 2])
    labels = annotate.soft_skill_labels(ids, horizon=3, num_classes=3)
    np.testing.assert_allclose(labels[0], [2 / 3, 1 / 3, 0])
    np.testing.assert_allclose(labels[1], [1 / 3, 1 / 3, 1 / 3])
    np.testing.assert_allclose(labels[2], [0, 0.5, 0.5])  # at the end: only the steps that exist
    np.testing.assert_allclose(labels[3], [0, 0, 1])
    np.testing.assert_allclose(labels.sum(-1), 1.0)


def test_single_skill_chunk_is_one_hot_and_bad_ids_are_refused():
    np.testing.assert_array_equal(annotate.soft_skill_labels(np.full(5, 2), 4, 4)[0], [0, 0, 1, 0])
    with pytest.raises(UserError, match="num_classes=3"):
        annotate.soft_skill_labels(np.array([0, 3]), 2, 3)


def test_normalizer_pads_to_32_floors_std_and_inverts():
    stats = {"action": {"mean": np.array([1.0, -2.0, 0.0]), "std": np.array([2.0, 0.5, 0.0])}}
    norm = annotate.Normalizer.from_stats(stats, "action", std_floor=1e-2)
    raw = np.array([[3.0, -1.0, 0.02]])
    normalised = norm.normalize(raw)
    assert normalised.shape == (1, 32)
    np.testing.assert_allclose(normalised[0, :3], [1.0, 2.0, 2.0])  # constant dim divided by the floor
    assert not normalised[0, 3:].any()
    np.testing.assert_allclose(norm.unnormalize(normalised), raw, rtol=1e-6)
    back = norm.unnormalize(torch.from_numpy(normalised).double())
    assert back.dtype == torch.float64 and torch.allclose(back, torch.from_numpy(raw))
    with pytest.raises(UserError, match="no mean/std for 'observation.state'"):
        annotate.Normalizer.from_stats(stats, "observation.state")
