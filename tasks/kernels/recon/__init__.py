"""Projections to slices: corrections (flats and darks, zingers, beam hardening, rings), the rotation centre, half acquisition, rebinning, the filters and back-projectors of FBP, FDK and gridrec.

Modules: ``correct``, ``rings``, ``prepare``, ``backproject``, ``fbp``, ``filters``, ``gridrec``, ``center``, ``center_cone``, ``center_vo``, ``axis``, ``axis_preview``, ``coverage``, ``halfacq``, ``rebin``.
"""
