"""The detector's count scale, apart from its numba kernels (:mod:`.detector`).

A parameter model checks its values against it without compiling anything.
"""

FULL_SCALE = 16383  # 14 bits
