"""Labels to triangle surfaces: marching cubes on blocks and their welding, checks of topology, smoothing and decimation through pymeshlab, and analytic shapes to measure against.

Modules: ``marching``, ``mcubes``, ``surfacing``, ``smoothing``, ``topology``, ``shapes``, ``contours``, ``slice_interpolation``.
"""
