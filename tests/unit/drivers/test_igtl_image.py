"""An OpenIGTLink IMAGE's pixels made grey and checked against the plane (drivers.imaging.igtl_image)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drivers.base import PlaneSpec
from drivers.errors import DeviceProtocolError
from drivers.imaging.igtl_image import grey_image, max_image_body

SPEC = PlaneSpec("center", 0, 5, 4, (0.3, 0.3), np.eye(4))
RNG = np.random.default_rng(3)


def test_grey_images_pass_unchanged_and_colour_is_converted_to_its_luma():
    grey = RNG.integers(0, 256, size=(1, 4, 5), dtype=np.uint8)
    assert np.array_equal(grey_image(grey, SPEC, "frames:center"), grey[0])
    rgb = RNG.integers(0, 256, size=(1, 4, 5, 3), dtype=np.uint8)
    assert np.array_equal(grey_image(rgb, SPEC, "frames:center"), cv2.cvtColor(rgb[0], cv2.COLOR_RGB2GRAY))
    rgba = np.concatenate([rgb, np.full((1, 4, 5, 1), 7, np.uint8)], axis=3)
    assert np.array_equal(grey_image(rgba, SPEC, "frames:center"), cv2.cvtColor(rgb[0], cv2.COLOR_RGB2GRAY))


def test_other_pixel_types_are_stretched_over_their_range():
    a = np.arange(20, dtype=">u2").reshape(1, 4, 5) * 100  # big-endian, as a sender may send it
    g = grey_image(a, SPEC, "frames:center")
    assert g.dtype == np.uint8 and g.shape == (4, 5) and g.min() == 0 and g.max() == 255
    rgb = np.repeat(np.linspace(0.0, 1.0, 20).reshape(1, 4, 5, 1), 3, axis=3)
    g = grey_image(rgb, SPEC, "frames:center")
    assert g.shape == (4, 5) and g[0, 0] == 0 and g[-1, -1] == 255


@pytest.mark.parametrize(
    ("pixels", "named"),
    [
        (np.zeros((1, 4, 6), np.uint8), "6x4 px, but plane 'center' is configured as 5x4 px"),
        (np.zeros((1, 0, 0), np.uint8), "0x0 px, but plane 'center'"),
        (np.zeros((2, 4, 5), np.uint8), "a volume of 2 slices"),
        (np.zeros((1, 4, 5, 5), np.uint8), "5 components per pixel"),
        (np.zeros((4, 5), np.uint8), "2-D pixel array"),
        (np.array([[[np.inf] * 5] * 4]), "not finite"),
        (np.zeros((1, 4, 5), np.complex64), "pixel type complex64"),
    ],
)
def test_what_the_plane_cannot_use_is_a_named_protocol_error(pixels: np.ndarray, named: str):
    with pytest.raises(DeviceProtocolError, match=named) as err:
        grey_image(pixels, SPEC, "frames:center", "Image")
    assert str(err.value).startswith("frames:center: IMAGE from 'Image': ")


def test_the_largest_body_allowed_covers_the_planes_biggest_image_and_no_more_than_twice_it():
    need = 72 + 5 * 4 * 4 * 8  # RGBA float64
    assert need <= max_image_body(SPEC) <= 2 * need
