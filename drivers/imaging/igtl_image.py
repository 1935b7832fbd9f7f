"""An OpenIGTLink IMAGE's pixels, checked against the plane they are for, as a grey image.

pyigtl unpacks an IMAGE into a (k, j, i[, components]) array of any of the protocol's scalar
types. What the daemon can track is one 2-D slice of exactly the plane's configured size: the
template, the ROI and the image-to-probe calibration are all in that plane's pixels. Anything
else (a volume, a colour format the daemon does not know, zero components, an empty image, a
size other than the plane's, float pixels that are not finite) is a named
:class:`~drivers.errors.DeviceProtocolError`, never an image that a later stage chokes on (an
IndexError there ended the reader task silently, and the stream just went quiet).

Pure: no I/O, no clock.
"""

from __future__ import annotations

import cv2
import numpy as np

from drivers.base import PlaneSpec
from drivers.errors import DeviceProtocolError

__all__ = ["IMAGE_HEADER_BYTES", "grey_image", "image_to_grey", "max_image_body"]

#: the IMAGE message's own header (version, components, type, endianness, coordinates, size,
#: matrix, sub-volume) ahead of the pixels, bytes
IMAGE_HEADER_BYTES = 72
#: the most components per pixel the protocol's colour images carry (RGBA), and the widest type (float64)
_MAX_COMPONENTS = 4
_MAX_SCALAR_BYTES = 8


def max_image_body(spec: PlaneSpec) -> int:
    """The largest IMAGE body a frame of this plane can need (RGBA float64; v2/v3 metadata
    aside, which is bounded by the same allowance again): a bigger one is refused before it is read."""
    pixels = spec.width_px * spec.height_px * _MAX_COMPONENTS * _MAX_SCALAR_BYTES
    return 2 * (IMAGE_HEADER_BYTES + pixels)


def image_to_grey(img: np.ndarray) -> np.ndarray:
    """A 2-D uint8 image from an IMAGE message's one-slice (1, j, i[, c]) array (c: 1, 3 or 4);
    other integer and float types are stretched to 0..255 by their range."""
    img = img[0]
    if img.ndim == 3:
        c = img.shape[-1]
        if c == 1:
            img = img[..., 0]
        elif img.dtype == np.uint8:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY if c == 3 else cv2.COLOR_RGBA2GRAY)
        else:  # the luma weights, in float: OpenCV's colour conversions take 8/16-bit and float32 only
            img = np.asarray(img[..., :3], dtype=np.float64) @ np.array([0.299, 0.587, 0.114])
    if img.dtype != np.uint8:
        lo, hi = float(img.min()), float(img.max())
        img = np.zeros(img.shape, np.uint8) if hi <= lo else ((img - lo) * (255.0 / (hi - lo))).astype(np.uint8)
    return np.ascontiguousarray(img)


def grey_image(img: np.ndarray, spec: PlaneSpec, device: str, sender: str = "") -> np.ndarray:
    """``img`` (pyigtl's array) checked against ``spec`` and made grey; DeviceProtocolError of
    ``device`` naming what is wrong (and the sending device name ``sender``) otherwise."""
    what = f"IMAGE from {sender!r}" if sender else "IMAGE"

    def bad(why: str) -> DeviceProtocolError:
        return DeviceProtocolError(device, f"{what}: {why}")

    a = np.asarray(img)
    if a.dtype.kind not in "iuf":
        raise bad(f"pixel type {a.dtype} is not an integer or float type")
    if a.ndim not in (3, 4):
        raise bad(f"{a.ndim}-D pixel array, expected (slices, rows, columns[, components])")
    k, rows, cols = a.shape[:3]
    comps = a.shape[3] if a.ndim == 4 else 1
    if k != 1:
        raise bad(f"a volume of {k} slices, not one 2-D image")
    if comps not in (1, 3, _MAX_COMPONENTS):
        raise bad(f"{comps} components per pixel, expected 1 (grey), 3 (RGB) or 4 (RGBA)")
    if (cols, rows) != (spec.width_px, spec.height_px):
        raise bad(f"{cols}x{rows} px, but plane {spec.name!r} is configured as {spec.width_px}x{spec.height_px} px")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise bad("pixel values that are not finite (NaN or infinity)")
    return image_to_grey(a)
