"""Slices to labels: thresholds from histograms, grey-scale morphology, markers (distance peaks, thin objects kept whole, and the study's slice links), the watershed, and label tables and scores.

Modules: ``distance``, ``labels``, ``matching``, ``morphology``, ``peel``, ``slicelinks``, ``thin``, ``thresholds``, ``watershed``.
"""
