"""Sparse 3D convolution on padded coordinate lists: kernel maps (`geometry`) and convolution forms (`conv`)."""
from ftjax.sparse.conv import conv_pairs, conv_submanifold, conv_table, masked_batch_norm
from ftjax.sparse.geometry import (OFFSETS, Geometry, GeometryError, GeometrySpec, Level, build_geometry,
                                   build_geometry_core, compact_rows, grow_spec, row_bucket, spec_for)

__all__ = ["OFFSETS", "Geometry", "GeometryError", "GeometrySpec", "Level", "build_geometry", "build_geometry_core",
           "compact_rows", "conv_pairs", "conv_submanifold", "conv_table", "grow_spec", "masked_batch_norm",
           "row_bucket", "spec_for"]
