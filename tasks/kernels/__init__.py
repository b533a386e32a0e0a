"""NumPy and numba kernels that the stages share.

Every kernel works on plain in-memory arrays and knows nothing of dask, zarr
or the engine; the stages wrap them chunk-parallel.
"""
