"""Headless still pictures of maps for figures (`lsm figure queries`): shaded voxel faces
(voxels.py), the z-buffer rasteriser (raster.py), one panel per (map, query) (panel.py), the grid figure and
its export (grid.py). No window, no display; the same input gives the same PNG bytes."""

from .grid import figure_queries

__all__ = ["figure_queries"]
