"""The VLMaps post-processing of a mask (methods.md §2.2): closing, blur, threshold, dilation,
on the 3D grid or top-down in 2D as the reference code does."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import LSMError
from ..latent_map import LatentMap
from .params import PostProcess


def _reach(pp: PostProcess) -> int:
    """How far (in cells) the enabled steps can move a mask's boundary, plus one."""
    radius = int(pp.truncate * pp.sigma + 0.5) if pp.blur else 0  # scipy's Gaussian kernel radius
    return (pp.closing_iterations if pp.closing else 0) + (pp.dilation_iterations if pp.dilation else 0) + radius + 1


def postprocess(m: LatentMap, mask: np.ndarray, pp: PostProcess) -> np.ndarray:
    """Apply the VLMaps post-processing to a voxel mask; returns the new mask on occupied voxels.

    3D: the steps run on the dense grid around the mask. Every step has a bounded reach, so the
    grid is the mask's bounding box grown by that reach (zeros beyond it): the result equals the
    steps on the map's whole bounding box padded so that closing is not eroded at its border
    (closing of X contains X), which tests check against scipy.ndimage. Top-down: the mask is
    pooled over height (OR per column), processed as an image and written back to every occupied
    voxel of each column (the reference code's ``postprocess=topdown``).
    """
    mask = np.asarray(mask, dtype=bool)
    if not pp.active:
        return mask.copy()
    if pp.where == "3d":
        if not mask.any():
            return mask.copy()
        reach = _reach(pp)
        sel = m.indices[mask]
        lo = sel.min(axis=0) - reach
        hi = sel.max(axis=0) + reach + 1
        g = np.zeros(tuple((hi - lo).tolist()), dtype=bool)
        loc = sel - lo
        g[loc[:, 0], loc[:, 1], loc[:, 2]] = True
        g = _grid_ops(g, pp)
        inside = np.all((m.indices >= lo) & (m.indices < hi), axis=1)
        out = np.zeros(m.n, dtype=bool)
        li = m.indices[inside] - lo
        out[inside] = g[li[:, 0], li[:, 1], li[:, 2]]
        return out
    if pp.where == "topdown":
        _, off = m.grid
        loc = m.indices - off
        shape2 = tuple(int(x) for x in loc[:, :2].max(axis=0) + 1)
        img = np.zeros(shape2, dtype=bool)
        np.logical_or.at(img, (loc[:, 0], loc[:, 1]), mask)
        reach = _reach(pp)
        out = _grid_ops(np.pad(img, reach), pp)[reach:-reach, reach:-reach]
        return out[loc[:, 0], loc[:, 1]]
    raise LSMError(f"unknown postprocess {pp.where!r}; expected 3d, topdown or none", field="postprocess")


def _dilate(a: np.ndarray) -> np.ndarray:
    """One binary dilation with the cross (6-connected in 3D, 4-connected in 2D); outside is False."""
    out = a.copy()
    for ax in range(a.ndim):
        lo = [slice(None)] * a.ndim
        hi = [slice(None)] * a.ndim
        lo[ax], hi[ax] = slice(1, None), slice(None, -1)
        out[tuple(lo)] |= a[tuple(hi)]
        out[tuple(hi)] |= a[tuple(lo)]
    return out


def _erode(a: np.ndarray) -> np.ndarray:
    """One binary erosion with the cross; cells beyond the array count as False (scipy's default)."""
    out = a.copy()
    for ax in range(a.ndim):
        lo = [slice(None)] * a.ndim
        hi = [slice(None)] * a.ndim
        lo[ax], hi[ax] = slice(1, None), slice(None, -1)
        out[tuple(lo)] &= a[tuple(hi)]
        out[tuple(hi)] &= a[tuple(lo)]
        edge = [slice(None)] * a.ndim
        for k in (0, -1):
            edge[ax] = k
            out[tuple(edge)] = False
    return out


def _grid_ops(g: np.ndarray, pp: PostProcess) -> np.ndarray:
    """Closing -> Gaussian blur -> > 0.5 -> dilation on a dense boolean grid whose mask lies at
    least ``_reach(pp)`` cells inside its border. Closing and dilation use the cross structuring
    element via array shifts (the same as scipy.ndimage's binary ops); the blur is
    scipy.ndimage.gaussian_filter."""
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
    return g
