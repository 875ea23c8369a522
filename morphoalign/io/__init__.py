"""Reading specimens: surface meshes (:mod:`morphoalign.io.meshes`: OFF, PLY, OBJ, STL) and point files
(:mod:`morphoalign.io.pointfiles`: TPS, CSV, text; 2D or 3D), with the atomic writers every export uses.

``morphoalign.io`` keeps the names of the mesh module, so ``from morphoalign.io import load_mesh`` reads as it
always did.
"""

from morphoalign.io.meshes import (
    MESH_EXTENSIONS,
    LoadReport,
    Specimen,
    atomic_write_bytes,
    atomic_write_text,
    find_mesh_files,
    load_mesh,
    load_specimens,
    write_clouds_csv,
    write_clouds_npz,
    write_ply,
)

__all__ = ["MESH_EXTENSIONS", "LoadReport", "Specimen", "atomic_write_bytes", "atomic_write_text", "find_mesh_files",
           "load_mesh", "load_specimens", "write_clouds_csv", "write_clouds_npz", "write_ply"]
