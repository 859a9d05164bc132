"""mrm-hil: hardware-in-the-loop runtime for modular robot manipulators on CAN."""

__version__ = "0.1.0"

# before any module imports numba: its kernel cache goes to the user's cache folder (mrm_hil/kernels.py)
from mrm_hil.kernels import use_kernel_cache as _use_kernel_cache

_use_kernel_cache()
