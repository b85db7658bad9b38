"""Parts of the render kernel compiled as functions of their own.

LLVM's compile time grows faster than linearly with the size of a function: the same SG
triangle integral traced 8 times inline into one kernel took 62 s to compile, 8 times as a
function of its own 4.2 s, and ran faster too (fewer register spills; 2^20 lanes x 4 integrals:
1.6 s against 2.9 s, llvm_ad_rgb on 2 cores). ``call`` makes such a function with a symbolic
one-target ``dr.switch``, which Dr.Jit emits as a function of the kernel's LLVM module; a packet
with no active lane skips the call, as a real branch does. The function must receive every
per-lane Dr.Jit array it reads as an argument (a symbolic call cannot capture the caller's
unevaluated variables; evaluated buffers and Python values it may capture). Dr.Jit 1.5 failed
("Unable to convert function return value") on such a call inside a symbolic loop inside two
nested calls, so the SG integral within ``one_bounce._lobe_over_triangle`` stays inline.
"""
import drjit as dr
import mitsuba as mi


def call(fn, *args, active):
    """fn(*args, active=...) evaluated on the lanes in `active` (zeros elsewhere) as a function
    of its own in the kernel; fn sees its mask as all True."""
    return dr.switch(mi.UInt32(0), [fn], *args, active=active)
