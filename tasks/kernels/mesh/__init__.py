"""Labels and surfaces to hexahedra: smoothed voxel meshes, the swept O-grid template along a spine, fitting to the surface, quality measures, and the Abaqus deck of a mesh.

Modules: ``hexfit``, ``hexquality``, ``hextemplate``, ``ogrid``, ``spine``, ``voxelhex``, ``abaqus``, ``hexrepair``.
"""
