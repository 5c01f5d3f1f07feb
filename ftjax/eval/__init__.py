"""Evaluation: column vegetation density (CVD) and, later, classification metrics, costmaps, temporal studies."""
from ftjax.eval.cvd import ColumnDensity, column_density, scene_cvd, voxel_cvd

__all__ = ["ColumnDensity", "column_density", "scene_cvd", "voxel_cvd"]
