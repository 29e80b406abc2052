"""Overlays map a patch grid (and the depth heads' token grid) back to source pixels exactly."""

import numpy as np
import pytest

from guidedvla.data.annotate import patch_coverage
from workbench import overlay


def one_hot(k: int, n: int) -> np.ndarray:
    v = np.zeros(n, np.float32)
    v[k] = 1
    return v


def test_a_patch_lights_exactly_its_block_when_no_resize_is_needed():
    index = overlay.patch_index_map(112, 112, 112, 14)
    heat = overlay.patches_to_pixels(one_hot(8 * 3 + 5, 64), index)  # row 3, column 5 of the 8x8 grid
    expected = np.zeros((112, 112))
    expected[42:56, 70:84] = 1
    np.testing.assert_array_equal(heat, expected)


@pytest.mark.parametrize(("height", "width", "pad"), [(100, 150, False), (100, 150, True), (90, 64, True)])
def test_the_pixels_of_each_patch_are_the_ones_the_annotation_assigns_to_it(height, width, pad):
    # patch_coverage (how object targets are made) of the pixels we draw for patch k must be >= 1/2 at k
    # and < 1/2 everywhere else, for resized and padded images alike
    index = overlay.patch_index_map(height, width, 112, 14, pad)
    drawn = {int(k) for k in np.unique(index) if k >= 0}
    for k in drawn:
        coverage = patch_coverage((index == k).astype(np.uint8), 112, 14, pad)
        assert coverage[k] >= 0.5
        assert np.all(np.delete(coverage, k) < 0.5)


def test_patches_that_lie_in_the_padding_are_never_drawn():
    # 56 x 112 padded to 112: the image sits in model rows 28..83, so patch rows 0, 1 and 6, 7 are all padding
    index = overlay.patch_index_map(56, 112, 112, 14, pad=True)
    rows = {int(k) // 8 for k in np.unique(index)}
    assert rows == {2, 3, 4, 5}
    assert index[0, 0] == 2 * 8 and index[-1, -1] == 5 * 8 + 7


def test_each_depth_token_spreads_one_unit_over_the_feature_cells_it_pooled():
    cells = overlay.depth_token_cells(14, 14, 4)  # the tiny model: 112 px, stride 8, 4x4 tokens
    np.testing.assert_allclose(cells.sum((1, 2)), 1.0, rtol=1e-6)
    even = overlay.depth_token_cells(8, 8, 4)  # pooling 8 -> 8 then merging 2x2: exactly 2x2 cells each
    expected = np.zeros((8, 8), np.float32)
    expected[2:4, 4:6] = 0.25
    np.testing.assert_allclose(even[1 * 4 + 2], expected)


def test_a_depth_token_lights_the_pixels_under_its_feature_cells():
    heat = overlay.depth_tokens_to_pixels(one_hot(0, 16), 4, 64, 8, 64, 64)  # 8x8 features, 4x4 tokens
    assert heat[:16, :16].min() > 0 and heat[16:].max() == 0 and heat[:, 16:].max() == 0
    np.testing.assert_allclose(heat.sum(), 1.0 * 64, rtol=1e-5)  # 4 cells x 0.25 x 64 pixels each


def test_outline_is_the_inner_boundary_of_the_mask():
    mask = np.zeros((6, 6), np.uint8)
    mask[1:5, 1:5] = 1
    line = overlay.outline(mask)
    assert line.sum() == 12 and not line[2:4, 2:4].any()


@pytest.mark.parametrize("mode", ["frame", "absolute"])
def test_the_colour_bar_range_is_the_one_normalise_applies(mode):
    heat = np.array([[0.2, 1.0], [3.0, 6.5]], np.float32)
    lo, hi = overlay.value_range(heat, mode)
    assert (lo, hi) == pytest.approx((0.2, 6.5) if mode == "frame" else (0.0, overlay.ABSOLUTE_SATURATION))
    np.testing.assert_allclose(
        overlay.normalise(heat, mode), np.clip((heat - lo) / (hi - lo), 0, 1), rtol=1e-6
    )


def test_the_colour_bar_spans_the_colormap_under_its_tick_values():
    bar = overlay.colour_bar(300, "viridis", 0.5, 2.5, "object heads")
    lut = overlay.colormap_lut("viridis")
    assert bar.shape == (overlay.BAR_HEIGHT, 300, 3)
    row = bar[20]  # through the gradient
    np.testing.assert_array_equal(row[6], lut[0])
    np.testing.assert_array_equal(row[300 - 7], lut[255])
    assert [label for _, label in overlay.bar_ticks(0.5, 2.5)] == ["0.5", "1", "1.5", "2", "2.5"]
    other = overlay.colour_bar(300, "viridis", 0.5, 9.0, "object heads")
    assert not np.array_equal(bar[27:], other[27:]) and np.array_equal(bar[15:25], other[15:25])
    flat = overlay.colour_bar(300, "viridis", 1.0, 1.0, "flat")  # no gradient when nothing varies
    assert (flat[15:] == 255).all()
