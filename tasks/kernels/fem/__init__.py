"""Hexahedra to an FE solution: the model (materials, loads, checks), CT-density materials, the built-in solver, CalculiX, and the decks of other solvers.

Modules: ``calculix``, ``femodel``, ``fesolve``, ``materials``, ``skfem_solver``, ``febio``, ``lsdyna``, ``hex8i``.
"""
