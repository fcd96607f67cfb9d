"""VLMaps post-processing for the dashboard: the voxels of ``backend.query.postprocess``, sooner.

``backend.query.postprocess`` (methods.md §2.2: closing 3x, Gaussian blur sigma 0.8, > 0.5,
dilation 1x, on the dense grid of the bounding box) pads the whole bounding box. The same voxels
come out of a smaller grid, because every step has a bounded reach:

- the closing of a set lies inside the set's bounding box (with the cross structuring element a
  cell beyond a face of the box is removed by the erosions), so the grid needs the mask's bounding
  box plus the closing's reach (the dilations' cells beyond it must exist for the erosions);
- the blurred value of a cell outside that box is below 0.5 (at most the kernel's half mass lies
  on the other side of a face), so ``> 0.5`` only holds inside the box, and the final dilation
  reaches one cell further;
- cells of the grid beyond the box are False, so scipy's 'reflect' border handling of the blur
  sees zeros either way.

Closing and dilation are done with array shifts (the 6-connected cross; outside counts as False,
as scipy.ndimage's default border value), the blur is ``scipy.ndimage.gaussian_filter`` exactly as
the query engine calls it. Tests check the result equals ``backend.query.postprocess``.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from backend.latent_map import LatentMap
from backend.query import PostProcess, postprocess as reference_postprocess


def _dilate(a: np.ndarray) -> np.ndarray:
    out = a.copy()
    out[1:] |= a[:-1]
    out[:-1] |= a[1:]
    out[:, 1:] |= a[:, :-1]
    out[:, :-1] |= a[:, 1:]
    out[:, :, 1:] |= a[:, :, :-1]
    out[:, :, :-1] |= a[:, :, 1:]
    return out


def _erode(a: np.ndarray) -> np.ndarray:
    out = a.copy()
    out[1:] &= a[:-1]
    out[:-1] &= a[1:]
    out[:, 1:] &= a[:, :-1]
    out[:, :-1] &= a[:, 1:]
    out[:, :, 1:] &= a[:, :, :-1]
    out[:, :, :-1] &= a[:, :, 1:]
    out[0] = out[-1] = False
    out[:, 0] = out[:, -1] = False
    out[:, :, 0] = out[:, :, -1] = False
    return out


def postprocess(m: LatentMap, mask: np.ndarray, pp: PostProcess) -> np.ndarray:
    """Post-processed mask on the occupied voxels; equal to ``backend.query.postprocess(m, mask, pp)``."""
    mask = np.asarray(mask, bool)
    if pp.where != "3d" or not pp.active or not mask.any():
        return reference_postprocess(m, mask, pp)
    radius = int(pp.truncate * pp.sigma + 0.5) if pp.blur else 0  # scipy's kernel radius
    margin = (pp.closing_iterations if pp.closing else 0) + (pp.dilation_iterations if pp.dilation else 0) \
        + radius + 2
    sel = m.indices[mask]
    lo = sel.min(axis=0) - margin
    hi = sel.max(axis=0) + margin + 1
    g = np.zeros(tuple((hi - lo).tolist()), bool)
    loc = sel - lo
    g[loc[:, 0], loc[:, 1], loc[:, 2]] = True
    if pp.closing:
        for _ in range(pp.closing_iterations):
            g = _dilate(g)
        for _ in range(pp.closing_iterations):
            g = _erode(g)
    if pp.blur:
        b = ndimage.gaussian_filter(g.astype(np.float32), sigma=pp.sigma, truncate=pp.truncate)
        g = b > 0.5 if pp.threshold else b > 0
    if pp.dilation:
        for _ in range(pp.dilation_iterations):
            g = _dilate(g)
    inside = np.all((m.indices >= lo) & (m.indices < hi), axis=1)
    out = np.zeros(m.n, bool)
    li = m.indices[inside] - lo
    out[inside] = g[li[:, 0], li[:, 1], li[:, 2]]
    return out


