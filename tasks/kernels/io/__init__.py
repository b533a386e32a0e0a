"""Readers of scanners' and volumes' files: projections with their flats, darks, angles and geometry, and reconstructed volumes with their spacing.

Modules: ``readers``, ``readers_bruker``, ``readers_dicom``, ``readers_nikon``, ``readers_nxtomo``, ``readers_volume``, ``readers_zeiss``, ``dicomseries``, ``scanfiles``.
"""
