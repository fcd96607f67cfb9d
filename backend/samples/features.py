"""The two simulated mapping methods: per-voxel features from caption embeddings, corrupted.

For voxel i (owner object o, position p, n_i observations) with object embeddings e (below) the
stored feature is

    signal_i = (1 - kappa) sum_k W_ik e_k + kappa ctx_i + room_weight c_room(i) + b t_bg + gap u_gap
    f_i      = norm_scale * mean_alpha_i * (signal_i + v_o V(p_i) + s_obs n_i^-gamma eps_i)
               / sqrt(|signal_i|^2 + v_o^2 + s_obs^2),        v_o = g view_weight min(1, sqrt(A_o) / view_extent_m)

- e_k, what the method makes of object k: its caption embedding (unit rows of the real text encoder)
  drawn towards the prototype of its kind (``prototype_weight``: the mean embedding of every style of
  its group; a 3D network loses colour and material), then towards the embedding of what it is for
  (``affordance_weight``: its group's phrase in :data:`catalogue.AFFORDANCES`, "a place to lie back
  and relax"; OpenScene distils OpenSeg, which learnt from image captions that say what people do
  with things), then towards the embedding of its class name
  (``name_weight``: a closed-vocabulary classifier such as LSeg), then mixed with the same of the
  most similar caption of another label by a share drawn in [0, g confusion] per object (whole-object
  confusion of look-alikes).
- W (boundary mixing): W = (1 - bleed_mix) * own + bleed_mix * bled, where ``own`` is the voxel's
  area share of each object surface inside it (several objects share a coarse voxel) and ``bled``
  is the same after a Gaussian blur of every object's surface area with standard deviation
  g * bleed_sigma_m (what image-based fusion does at object boundaries), both row-normalised.
- ctx_i (``context_weight`` kappa): the unit area-weighted mean of the embeddings of the *other*
  objects within about ``context_sigma_m`` (a coarse grid fixed in metres): image features see the
  whole image around a pixel, so a floor or a table top takes on what stands on it, differently in
  every room.
- c_room: the embedding of the room phrase ("a kitchen"); t_bg, weight b = ``background_weight``: the
  embedding of ``background_text`` ("other"), LSeg's catch-all class, in every observation.
- u_gap, weight gap = ``modality_gap``: a fixed unit direction per method in the text encoder's null
  space (:func:`_text_null_space`: no text embedding has a component along it). Image-derived
  features sit apart from the text embeddings of a vision-language space; the gap lowers every cosine
  with a text by the same factor per voxel (about 0.3 for a voxel of the queried object, what a fixed
  threshold such as the dashboard's 0.25 acts on) and changes no argmax: segmentation and VLMaps
  querying give what they gave without it.
- V(p): low-frequency view-dependent drift, sqrt(2/K) sum_k cos(w_k . p + phi_k) u_k with random
  frequencies w_k ~ N(0, 1/view_length^2) and random unit directions u_k: a share
  ``view_semantic_share`` in the caption span, the rest (appearance no text describes) in the text
  null space orthogonal to u_gap, so it spreads the features (dispersion, W2) without making one text
  win over another; smooth in space; its weight grows with the object's visible area A_o up to
  ``view_extent_m`` (a floor or a wall is seen piecewise in images of different content).
- eps_i: per-voxel noise of unit expected norm; a share ``semantic_share`` of its variance lies in
  the span of the caption vocabulary (semantic confusion: its top ``semantic_rank`` singular
  directions), the rest is isotropic, drawn in a random ``iso_rank``-dimensional orthonormal
  subspace (its variance along any fixed direction, hence its effect on cosines, is that of fully
  isotropic noise, at a fraction of the random draws).
- s_obs = g * voxel_noise; gamma = noise_obs_exponent (0.5: independent views average out).
- n_i = 1 + Poisson(obs_per_m2 * area_i * coverage(p_i)); mean_alpha_i is the mean of n_i draws of
  alpha ~ U(alpha_min, 1): the norm behaves like a weighted running mean (noisy for few views).
- g = 1 + deg(cell), deg = scale_sensitivity * |log10(cell / native_cell_m)|^scale_exponent: 1 for
  vlmaps-sim, growing away from 0.02 m for openscene-sim (1.4 at 0.05 m, 2.2 at 0.1 m, 3.5 at 0.2 m);
  it multiplies the bleeding, the view drift, the noise and the confusion.

Weights stored with the map: the sum of the observation confidences, n_i * mean_alpha_i.
All arithmetic is float32 (numpy/torch GEMMs), chunked over voxels; the result is cast to float16.
Torch runs with one intra-op thread here (:func:`one_torch_thread`): the results then do not depend
on the process's thread setting (byte-identical maps anywhere), and shared cores are not stalled.
"""

from __future__ import annotations

import contextlib
import math
import threading
from typing import Iterator

import numpy as np
import scipy.sparse as sp
import torch
from scipy import ndimage
from scipy.special import erf

from ..errors import LSMError
from ..labels import mpcat40
from ..progress import Progress, tick
from ..threads import torch_threads
from .catalogue import AFFORDANCES, AFFORDANCE_TEXTS, STYLES, all_captions, label_of_group
from .houses import House
from .params import METHODS, SimParams
from .voxelise import Voxels

# voxels per chunk: its float32 temporaries (8192 x 384 x 4 B = 12.6 MB) stay below glibc's mmap threshold,
# so they are reused from the heap instead of being mapped and zero-filled anew for every chunk (at 32768
# that cost as much system time as the arithmetic); rows do not depend on it (same bytes)
CHUNK = 8192
_EMB: dict[str, dict[str, np.ndarray]] = {}
_SVD: dict[str, tuple[np.ndarray, np.ndarray]] = {}
_TEXT: dict[tuple, dict[str, np.ndarray]] = {}
_EMB_LOCK = threading.RLock()

__all__ = ["SimParams", "METHODS", "caption_embeddings", "simulate_features", "mixing_weights"]


_THREADS_LOCK = threading.RLock()


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run torch with one intra-op thread inside the block (:func:`backend.threads.torch_threads`),
    one block at a time: two threads never restore each other's count in the middle of a simulation."""
    with _THREADS_LOCK, torch_threads(1):
        yield


def caption_embeddings(encoder) -> dict[str, np.ndarray]:
    """Unit embeddings of the whole caption vocabulary, encoded once in one fixed batch.

    Encoding the same list in the same order every time keeps embeddings (and so the maps)
    bit-identical whichever houses are generated.
    """
    with _EMB_LOCK:
        if encoder.id not in _EMB:
            caps = all_captions()
            with one_torch_thread():
                v = np.asarray(encoder.encode(caps), np.float32)
            if v.shape != (len(caps), encoder.dim):
                raise LSMError(f"encoder {encoder.id!r} returned {v.shape}, expected ({len(caps)}, {encoder.dim})",
                               field="encoder")
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            _EMB[encoder.id] = dict(zip(caps, v))
            with one_torch_thread():
                t = torch.linalg.svd(torch.from_numpy(v), full_matrices=False)
            _SVD[encoder.id] = (t.S.numpy().astype(np.float64), t.Vh.numpy())
        return _EMB[encoder.id]


def _semantic_basis(encoder, rank: int) -> np.ndarray:
    """(r, D) rows spanning the caption vocabulary, scaled so z @ basis (z ~ N(0, I)) has unit E|.|^2."""
    caption_embeddings(encoder)
    sv, vt = _SVD[encoder.id]
    r = min(rank, len(sv))
    return (sv[:r, None] * vt[:r] / math.sqrt(float((sv[:r] ** 2).sum()))).astype(np.float32)


def _rownorm(m: sp.csr_matrix) -> sp.csr_matrix:
    s = np.asarray(m.sum(axis=1)).ravel()
    inv = np.where(s > 0, 1.0 / np.maximum(s, 1e-30), 0.0).astype(np.float32)
    return sp.csr_matrix(sp.diags(inv) @ m, dtype=np.float32)


def mixing_weights(vox: Voxels, sigma_m: float, mix: float) -> sp.csr_matrix:
    """(N, n_objects) row-stochastic object weights: own surface share blended with the bled share."""
    own = _rownorm(vox.comp)
    sv = sigma_m / vox.cell_size
    if sv < 0.3 or mix <= 0:
        return own
    m = int(math.ceil(3 * sv))
    idx = vox.indices.astype(np.int64)
    shape = tuple(int(x) for x in idx.max(axis=0) + 1)
    vol = np.full(shape, -1, np.int32)
    vol[idx[:, 0], idx[:, 1], idx[:, 2]] = np.arange(vox.n, dtype=np.int32)
    csc = vox.comp.tocsc()
    rows, cols, vals = [], [], []
    for o in range(csc.shape[1]):
        r = csc.indices[csc.indptr[o]:csc.indptr[o + 1]]
        if len(r) == 0:
            continue
        a = csc.data[csc.indptr[o]:csc.indptr[o + 1]]
        loc = idx[r]
        lo = np.maximum(loc.min(axis=0) - m, 0)
        hi = np.minimum(loc.max(axis=0) + m + 1, shape)
        dense = np.zeros(tuple(hi - lo), np.float32)
        rel = loc - lo
        dense[rel[:, 0], rel[:, 1], rel[:, 2]] = a
        blur = ndimage.gaussian_filter(dense, sigma=sv, mode="constant", truncate=3.0)
        sub = vol[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        hit = sub >= 0
        rr, vv = sub[hit], blur[hit]
        ok = vv > 1e-3 * float(vv.max())
        rows.append(rr[ok])
        cols.append(np.full(int(ok.sum()), o, np.int32))
        vals.append(vv[ok])
    bled = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=vox.comp.shape)
    return sp.csr_matrix((1 - mix) * own + mix * _rownorm(bled), dtype=np.float32)


def _texts_unit(encoder, texts: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Unit embeddings of ``texts``, encoded in one fixed batch (the same bits every time)."""
    key = (encoder.id, texts)
    with _EMB_LOCK:
        if key not in _TEXT:
            with one_torch_thread():
                v = np.asarray(encoder.encode(list(texts)), np.float32)
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            _TEXT[key] = dict(zip(texts, v))
        return _TEXT[key]


def _confusers(encoder) -> dict[str, tuple[str, str]]:
    """For every object caption, the most similar caption (by embedding) of another mpcat40 label,
    with its style group."""
    emb = caption_embeddings(encoder)
    caps = list(dict.fromkeys((st.caption, g) for g, styles in STYLES.items() for st in styles))
    v = np.stack([emb[c] for c, _ in caps])
    sim = v @ v.T
    labs = np.array([label_of_group(g) for _, g in caps])
    sim[labs[:, None] == labs[None, :]] = -np.inf
    return {c: caps[int(np.argmax(sim[i]))] for i, (c, _) in enumerate(caps)}


GAP_FRAMES = ("There is {} in the scene.", "There is the {} in the scene.", "a photo of {} in the scene.",
              "a photo of the {} in the scene.", "a photo of one {} in the scene.", "I took a picture of {}.")


def _text_null_space(encoder) -> torch.Tensor:
    """(k, D) orthonormal rows that no text embedding has a component along: what no text describes.

    The text encoder's embeddings of a broad text set (the caption vocabulary, the style group
    names, the background text and the 42 mpcat40 names in :data:`GAP_FRAMES`: more texts than
    dimensions) reveal its null space (minilm's embeddings all lie in a 381-d subspace: k = 3); an
    encoder without one gets its 3 least-used directions (the smallest singular vectors).
    Torch float64 in the caller's single thread (the same bits everywhere)."""
    key = (encoder.id, "null")
    with _EMB_LOCK:
        if key not in _TEXT:
            names = [n.replace("_", " ") for n in mpcat40().names]
            texts = tuple(dict.fromkeys(all_captions() + list(GROUP_NAMES) + ["other"] +
                                        [fr.format(n) for fr in GAP_FRAMES for n in names]))
            text = np.stack(list(_texts_unit(encoder, texts).values())).astype(np.float64)
            _, sv, vt = torch.linalg.svd(torch.from_numpy(text), full_matrices=True)
            sv = torch.cat([sv, torch.zeros(vt.shape[0] - len(sv), dtype=sv.dtype)])
            null = vt[sv < 1e-6 * sv[0]]
            _TEXT[key] = null if len(null) >= 3 else vt[-3:]
        return _TEXT[key]


def _in_null_space(encoder, v: np.ndarray, *, besides: np.ndarray | None = None) -> np.ndarray:
    """Rows of ``v`` projected onto the text null space (orthogonal to the unit vector ``besides``
    too, if given) and made unit (float32)."""
    null = _text_null_space(encoder)
    r = (torch.from_numpy(np.asarray(v, np.float64)) @ null.T) @ null
    if besides is not None:
        b = torch.from_numpy(np.asarray(besides, np.float64))
        r = r - (r @ b)[..., None] * b
    return (r / torch.linalg.vector_norm(r, dim=-1, keepdim=True)).numpy().astype(np.float32)


def _gap_direction(encoder, mcode: int) -> np.ndarray:
    """The modality-gap direction of a method: a fixed random vector per method in the text null
    space (so every query's cosine is scaled and none is shifted); the same in every house and at
    every cell size."""
    return _in_null_space(encoder, np.random.default_rng([mcode, 4]).standard_normal(encoder.dim))


def _prototype(emb: dict[str, np.ndarray], group: str) -> np.ndarray:
    """Unit mean of the caption embeddings of every style of a group: what its instances share
    whatever their colour or material."""
    v = np.mean([emb[st.caption] for st in STYLES[group]], axis=0)
    return (v / np.linalg.norm(v)).astype(np.float32)


def group_name(group: str) -> str:
    """The category name of a style group in the simulated training vocabulary ("coffee_table" ->
    "coffee table")."""
    return group.replace("_", " ")


GROUP_NAMES = tuple(group_name(g) for g in STYLES)


def context_field(vox: Voxels, sigma_m: float, grid_m: float) -> tuple[sp.csr_matrix, np.ndarray]:
    """The surroundings of every voxel as a read-back matrix R (N, cells) and a grid G (cells, objects).

    Every object's surface area is splatted trilinearly onto a coarse grid of ``grid_m`` cells fixed
    in metres and blurred with a Gaussian of ``sigma_m`` (truncated at 3 sigma); ``R[i] @ G`` is the
    blurred area of each object at voxel i (trilinear read-back): a smooth field that does not depend
    on the voxel size. Sparse products only (deterministic sums).
    """
    pos = vox.positions.astype(np.float64) / grid_m
    lo = np.floor(pos.min(axis=0)) - 1
    rel = pos - lo - 0.5  # coarse cell c has its centre at c + 0.5
    base = np.floor(rel).astype(np.int64)
    frac = (rel - base).astype(np.float32)
    shape = tuple(int(x) for x in base.max(axis=0) + 2)
    rows, cols, vals = [], [], []
    for corner in range(8):
        d = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        rows.append(np.arange(vox.n))
        cols.append(np.ravel_multi_index(tuple((base + d).T), shape))
        vals.append(np.prod(np.where(d == 1, frac, 1 - frac), axis=1))
    R = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(vox.n, int(np.prod(shape))), dtype=np.float32)
    splat = np.asarray((R.T @ vox.comp).todense(), np.float32).reshape(shape + (vox.comp.shape[1],))
    s = sigma_m / grid_m
    grid = ndimage.gaussian_filter(splat, sigma=(s, s, s, 0), mode="constant", truncate=3.0)
    return R, grid.reshape(-1, grid.shape[-1])


def _context(R: sp.csr_matrix, G: np.ndarray, owner: np.ndarray, e_obj: np.ndarray) -> np.ndarray:
    """(m, D) unit vectors: the area-weighted mean caption embedding of the objects around each voxel
    of a chunk (rows of R), its own object left out (a voxel's own evidence is its object term)."""
    B = np.asarray(R @ G, np.float32)
    B[np.arange(len(owner)), owner] = 0.0
    c = B @ e_obj
    n = np.linalg.norm(c, axis=1, keepdims=True)
    return np.where(n > 1e-12, c / np.maximum(n, 1e-12), 0.0).astype(np.float32)


def _fourier(rng: np.random.Generator, k: int, length: float) -> tuple[np.ndarray, np.ndarray]:
    return (rng.standard_normal((k, 3)) / length).astype(np.float32), rng.uniform(0, 2 * np.pi, k).astype(np.float32)


def _field(pos: torch.Tensor, omega: np.ndarray, phase: np.ndarray) -> torch.Tensor:
    """(m, K) random Fourier features sqrt(2/K) cos(w . p + phi): a unit-variance smooth field basis."""
    z = torch.addmm(torch.from_numpy(phase), pos, torch.from_numpy(np.ascontiguousarray(omega.T)))
    return torch.cos(z).mul_(math.sqrt(2.0 / len(phase)))


def simulate_features(house: House, vox: Voxels, method: str, encoder, *, seed: int = 0,
                      params: SimParams | None = None, progress: Progress = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Features (N, D) float16 and weights (N,) float32 of ``method`` for a voxelised house."""
    with one_torch_thread():
        return _simulate_features(house, vox, method, encoder, seed, params, progress)


def _simulate_features(house, vox, method, encoder, seed, params, progress):
    if method not in METHODS:
        raise LSMError(f"unknown simulated method {method!r}; expected one of {', '.join(METHODS)}", field="method")
    p = params or SimParams()
    g = lambda name: p.get(name, method)  # noqa: E731
    cs = vox.cell_size
    grow = 1.0 + p.degradation(method, cs)
    mcode = METHODS.index(method)
    emb = caption_embeddings(encoder)
    dim = encoder.dim
    objs = house.objects
    nu, pi, zeta, af = g("name_weight"), g("prototype_weight"), g("confusion"), g("affordance_weight")
    names = _texts_unit(encoder, GROUP_NAMES) if nu > 0 else {}
    uses = _texts_unit(encoder, AFFORDANCE_TEXTS) if af > 0 else {}

    def look(caption: str, group: str) -> np.ndarray:
        """An object's embedding as the method sees it: its caption, drawn towards its kind's shape
        prototype (a 3D network), towards what it is for (caption-trained features) and towards its
        class name (closed-vocabulary training)."""
        v = emb[caption]
        if pi > 0:
            v = (1 - pi) * v + pi * _prototype(emb, group)
        if af > 0:
            v = (1 - af) * v + af * uses[AFFORDANCES[group]]
        if nu > 0:
            v = (1 - nu) * v + nu * names[group_name(group)]
        return v / np.linalg.norm(v)

    e_obj = np.stack([look(o.caption, o.group) for o in objs])
    if zeta > 0:  # whole objects partly taken for the most similar thing of another category
        conf = _confusers(encoder)
        u = np.random.default_rng([int(seed), int(house.seed), mcode, 3]).uniform(0.0, 1.0, len(objs))
        z = np.minimum(0.9, zeta * grow * u)[:, None].astype(np.float32)
        e_obj = (1 - z) * e_obj + z * np.stack([look(*conf[o.caption]) for o in objs])
        e_obj /= np.linalg.norm(e_obj, axis=1, keepdims=True)
    e_obj = e_obj.astype(np.float32)
    room_vec = np.stack([emb[r.caption] for r in house.rooms])
    c_obj = np.stack([room_vec[list(o.rooms)].mean(axis=0) for o in objs])
    c_obj /= np.linalg.norm(c_obj, axis=1, keepdims=True)

    basis = _semantic_basis(encoder, p.semantic_rank)
    r = basis.shape[0]
    q = g("semantic_share")

    # cell-size independent random fields (the same house looks alike at every cell size)
    rf = np.random.default_rng([int(seed), int(house.seed), mcode, 1])
    K = p.view_terms
    om_v, ph_v = _fourier(rf, K, g("view_length_m"))
    dirs_iso = rf.standard_normal((K, dim)).astype(np.float32)
    dirs_sem = (torch.from_numpy(rf.standard_normal((K, r)).astype(np.float32)) @ torch.from_numpy(basis)).numpy()
    qv = g("view_semantic_share")
    # the appearance share of the drift lies where no text embedding has a component, besides the
    # modality gap (it spreads the features and lowers their cosines, never favours one text over another)
    dirs = math.sqrt(1 - qv) * _in_null_space(encoder, dirs_iso, besides=_gap_direction(encoder, mcode)) + \
        math.sqrt(qv) * dirs_sem / np.linalg.norm(dirs_sem, axis=1, keepdims=True)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    om_c, ph_c = _fourier(rf, K, p.coverage_length_m)
    iso = torch.linalg.qr(torch.from_numpy(rf.standard_normal((dim, p.iso_rank)).astype(np.float32))).Q.T
    # one noise basis: z (m, r + iso_rank) @ noise_basis has unit expected squared norm
    noise_basis = torch.cat([math.sqrt(q) * torch.from_numpy(basis), math.sqrt(1 - q) * iso / math.sqrt(p.iso_rank)])

    rv = np.random.default_rng([int(seed), int(house.seed), mcode, int(round(cs * 1e6)), 2])
    tg = torch.Generator().manual_seed(int(rv.integers(2**62)))  # torch draws the bulk normals (faster)
    pos = torch.from_numpy(vox.positions.astype(np.float32))
    # observations and the running mean of their confidences
    cov_min = g("coverage_min")
    fc = _field(pos, om_c, ph_c).sum(dim=1).numpy().astype(np.float64)
    cover = cov_min + (1 - cov_min) * 0.5 * (1 + erf(fc / math.sqrt(2)))
    ceiling = np.array([o.label_name == "ceiling" for o in objs])[vox.obj]
    cover = np.where(ceiling, cover * g("ceiling_coverage"), cover)
    n_obs = 1 + rv.poisson(g("obs_per_m2") * vox.area.astype(np.float64) * cover)
    amin = g("alpha_min")
    mu, sd = (1 + amin) / 2, (1 - amin) / math.sqrt(12)
    alpha = np.clip(mu + sd / np.sqrt(n_obs) * rv.standard_normal(vox.n), amin, 1.0).astype(np.float32)

    tick(progress, 0.05, f"{method}: boundary mixing")
    W = mixing_weights(vox, g("bleed_sigma_m") * grow, g("bleed_mix"))
    kappa = g("context_weight")
    ctx = context_field(vox, p.context_sigma_m, p.context_grid_m) if kappa > 0 else None
    t_bg = torch.from_numpy(g("background_weight") * _texts_unit(encoder, (p.background_text,))[p.background_text]
                            + g("modality_gap") * _gap_direction(encoder, mcode))
    s_obs = g("voxel_noise") * grow
    noise_scale = (s_obs * n_obs.astype(np.float32) ** (-g("noise_obs_exponent"))).astype(np.float32)
    noise_basis = noise_basis.contiguous()
    w_room, w_view = g("room_weight"), g("view_weight") * grow
    # the drift of an object's features across views grows with its size (seen piecewise, in images of
    # different content); objects of view_extent_m and more drift by the full view_weight
    ext = g("view_extent_m")
    obj_area = np.asarray(vox.comp.sum(axis=0)).ravel()
    v_obj = np.minimum(1.0, np.sqrt(obj_area) / ext) if ext > 0 else np.ones(len(objs))
    t_v = torch.from_numpy(v_obj.astype(np.float32))
    scale = g("norm_scale")

    out = np.empty((vox.n, dim), np.float16)
    mix_basis = torch.cat([w_view * torch.from_numpy(dirs), noise_basis])
    t_room = torch.from_numpy(c_obj.astype(np.float32))
    t_owner = torch.from_numpy(vox.obj.astype(np.int64))
    t_ns = torch.from_numpy(noise_scale)
    t_gain = torch.from_numpy((scale * alpha).astype(np.float32))
    rn = noise_basis.shape[0]
    with torch.inference_mode():
        for s in range(0, vox.n, CHUNK):
            e = min(vox.n, s + CHUNK)
            sig = torch.from_numpy(np.asarray(W[s:e] @ e_obj, dtype=np.float32))
            if ctx is not None:
                sig.mul_(1 - kappa).add_(torch.from_numpy(_context(ctx[0][s:e], ctx[1], vox.obj[s:e], e_obj)),
                                         alpha=kappa)
            sig.add_(t_room[t_owner[s:e]], alpha=w_room).add_(t_bg)
            vi = t_v[t_owner[s:e]]
            denom = torch.linalg.vector_norm(sig, dim=1).square_().add_(vi.square() * w_view ** 2 + s_obs ** 2).sqrt_()
            # view-dependent field and per-voxel noise in one GEMM: [v_o V | n^-gamma z] @ [v dirs; s_obs basis]
            z = torch.cat([_field(pos[s:e], om_v, ph_v).mul_(vi[:, None]),
                           torch.randn((e - s, rn), generator=tg).mul_(t_ns[s:e, None])], dim=1)
            sig.addmm_(z, mix_basis)
            sig.mul_((t_gain[s:e] / denom)[:, None])
            out[s:e] = sig.half().numpy()
            tick(progress, 0.1 + 0.9 * e / vox.n, f"{method}: features")
    weights = (n_obs * alpha).astype(np.float32)
    info = {"degradation": round(p.degradation(method, cs), 6), "mean_observations": float(n_obs.mean())}
    return out, weights, info
