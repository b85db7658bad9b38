"""Image files and tone mapping for linear HDR renders.

Images are numpy float32 arrays of shape (H, W, 3) in linear Rec.709/sRGB primaries, the units
Mitsuba's hdrfilm writes (radiance). EXR goes through OpenImageIO, synchronously: Mitsuba's
asynchronous EXR writer can hang the process (MITSUBA.md §6).
"""
from pathlib import Path

import numpy as np
import OpenImageIO as oiio


def _write(path, pixels, fmt):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OSError(f"cannot write {path}: {oiio.geterror()}")
    try:
        if not out.open(str(path), oiio.ImageSpec(w, h, c, fmt)) or not out.write_image(pixels):
            raise OSError(f"cannot write {path}: {out.geterror()}")
    finally:
        out.close()


def as_rgb(img):
    """Any (H, W, 3) image (numpy, Mitsuba TensorXf, Bitmap) as a contiguous float32 array."""
    arr = np.array(img, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def write_exr(path, img):
    """Write a linear float32 RGB EXR."""
    _write(path, as_rgb(img), oiio.FLOAT)


def read_exr(path):
    """Read an RGB(A) image file as linear float32 (H, W, 3)."""
    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise OSError(f"cannot read {path}: {buf.geterror()}")
    return np.ascontiguousarray(buf.get_pixels(oiio.FLOAT)[..., :3], dtype=np.float32)


def tonemap(img, exposure=0.0):
    """Linear radiance -> display sRGB in [0, 1]: scale by 2**exposure, clip, sRGB transfer curve."""
    x = np.clip(as_rgb(img) * np.float32(2.0 ** exposure), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def write_png(path, img, exposure=0.0):
    """Write the tone-mapped image (see ``tonemap``) as an 8-bit sRGB PNG."""
    _write(path, np.round(tonemap(img, exposure) * 255).astype(np.uint8), oiio.UINT8)
