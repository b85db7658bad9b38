"""numpy -> Dr.Jit arrays that always give the same kernel.

Dr.Jit's LLVM backend reads a numpy-backed array in place and writes the pointer's alignment
into the kernel (``align 64`` or ``align 1``), so the same computation compiled again whenever
numpy happened to allocate an input differently: each render of a scene could pay seconds of
compilation. Copying the values into a 64-byte-aligned buffer first keeps the kernel's hash,
and with it Dr.Jit's kernel cache, stable.
"""
import numpy as np

ALIGNMENT = 64


def aligned(values, dtype):
    """A C-contiguous copy of `values` (flattened) whose data starts on a 64-byte boundary."""
    values = np.asarray(values, dtype=dtype).ravel()
    itemsize = np.dtype(dtype).itemsize
    raw = np.empty(values.size + ALIGNMENT // itemsize, dtype=dtype)
    offset = (-raw.ctypes.data % ALIGNMENT) // itemsize
    out = raw[offset:offset + values.size]
    out[...] = values
    return out


def to_device(array_type, values, dtype=np.float32):
    """array_type (e.g. mi.Float, mi.UInt32, mi.Float64) holding `values`, flattened."""
    return array_type(aligned(values, dtype))
