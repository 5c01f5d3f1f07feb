"""OHM-exact NDT-TM voxel mapping (`../shared/spec/mapping.md`): unbounded block storage, two orderings.

    m = new_map(MapParams(ray_length_max=5.0, exclude_origin=True))
    m = integrate(m, rays)                       # RayBatch in the world frame, applied in order
    table = voxel_table(m)                       # every touched voxel, all layers by name
    write_voxels_csv(m, "voxels.csv")            # OHM golden CSV columns
"""
from .api import ORDERINGS, integrate
from .batched import MapError
from .export import CSV_COLUMNS, load_map, save_map, voxel_table, write_voxels_csv, write_voxels_ply
from .layers import LAYER_SPEC, Layers
from .params import MapParams
from .rays import RayBatch
from .state import MapStats, VoxelMap, map_nbytes, new_map
from .window import cull, local_window

__all__ = ["CSV_COLUMNS", "LAYER_SPEC", "Layers", "MapError", "MapParams", "MapStats", "ORDERINGS", "RayBatch",
           "VoxelMap", "cull", "integrate", "load_map", "local_window", "map_nbytes", "new_map", "save_map",
           "voxel_table", "write_voxels_csv", "write_voxels_ply"]
