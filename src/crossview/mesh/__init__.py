"""Visibility-based meshing of the fused cloud (seed 3.4.1).

Points are merged (`prepare`; the satellite heights denoised and wall points added
from their height jumps, `heightfield`), tetrahedralized (`delaunay`), rays from the ground
cameras and vertical rays above the gridded satellite points are walked through
the tetrahedra (`raywalk`) to give soft-visibility weights, with a height-field
prior from the satellite points (`visibility`), the
tetrahedra are labelled free / full by an s-t minimum cut (`mincut`) and the
faces between the two labels form the surface (`surface`), which is cleaned
(`cleanup`). `reconstruct.mesh_points` chains these on one tile; `tiles` splits a
large scene into overlapping tiles run as executor tasks; `stage` is the I/O.
"""
