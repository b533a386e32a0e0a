"""The simulated scanner: analytic phantoms, forward projectors, tube spectra and the detector.

Modules: ``phantoms``, ``project``, ``raypaths``, ``detector``, ``counts``, ``spectrum``.
"""
