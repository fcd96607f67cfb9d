/* The 3d post-processing's inner loops (backend/query/postprocess.py; docs/methods.md §2.2).
 *
 * lsm_spread: cross steps over the occupied voxels' 6-neighbour table, level by level.
 * lsm_blur_tiles: the separable Gaussian sums of a set of tiles, each in a dense buffer of its
 *   grown tile (side p = b + 2 radius) of which only the touched cells are visited and cleared.
 *
 * Plain C99, no intrinsics; compiled on first use like the dot kernels (backend/products.py) and
 * called through ctypes (which releases the GIL), so batches of tiles run on the product workers.
 */
#include <stdint.h>
#include <stdlib.h>

/* dist[i] = steps from a seed to voxel i (0 for seeds, -1 where not reached within depth); only
 * into voxels with within[i] != 0 when within is given. nbr: (n, 6) int32, -1 = no neighbour.
 * Returns 0, or -1 when memory runs out. */
int lsm_spread(const int32_t *nbr, int64_t n, const uint8_t *seeds, const uint8_t *within, int32_t depth,
               int32_t *dist) {
    int64_t *a = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n > 0 ? n : 1));
    int64_t *b = (int64_t *)malloc(sizeof(int64_t) * (size_t)(n > 0 ? n : 1));
    if (!a || !b) { free(a); free(b); return -1; }
    int64_t na = 0;
    for (int64_t i = 0; i < n; i++) {
        dist[i] = seeds[i] ? 0 : -1;
        if (seeds[i]) a[na++] = i;
    }
    for (int32_t d = 1; d <= depth && na; d++) {
        int64_t nb = 0;
        for (int64_t f = 0; f < na; f++) {
            const int32_t *q = nbr + 6 * a[f];
            for (int j = 0; j < 6; j++) {
                int32_t v = q[j];
                if (v >= 0 && dist[v] < 0 && (!within || within[v])) {
                    dist[v] = d;
                    b[nb++] = v;
                }
            }
        }
        int64_t *t = a; a = b; b = t; na = nb;
    }
    free(a); free(b);
    return 0;
}

static const int PERMS[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};

/* For the selected tiles sel[i0:i1]: out[v] = sum of the Gaussian weights w (2 radius + 1 taps per
 * axis, separable) of the tile's sources (entries starts[t]:starts[t+1] of pack/row, only those
 * whose voxel row has within[row] != 0 when within is given) at each voxel v of the tile (targets
 * tstarts[t]:tstarts[t+1], position tpos[v] in the grown tile). Passes along perm[t]'s axes in
 * order, each keeping the cells inside the tile along its axis (the only ones the next read). pack:
 * positions in the grown tile, 21 bits per axis (x << 42 | y << 21 | z). Returns 0, or -1 when
 * memory runs out. */
int lsm_blur_tiles(const int64_t *sel, int64_t i0, int64_t i1, const int64_t *starts, const int64_t *pack,
                   const int32_t *row, const uint8_t *within, const int64_t *tstarts, const int64_t *targets,
                   const int16_t *tpos, const int64_t *perm, const double *w, int32_t radius, int32_t b,
                   int32_t p, double *out) {
    const int64_t cells = (int64_t)p * p * p;
    double *b1 = (double *)calloc((size_t)cells, sizeof(double));
    double *b2 = (double *)calloc((size_t)cells, sizeof(double));
    int32_t *l1 = (int32_t *)malloc(sizeof(int32_t) * (size_t)cells);
    int32_t *l2 = (int32_t *)malloc(sizeof(int32_t) * (size_t)cells);
    if (!b1 || !b2 || !l1 || !l2) { free(b1); free(b2); free(l1); free(l2); return -1; }
    const int64_t stride[3] = {(int64_t)p * p, p, 1};
    const int64_t mask = (1LL << 21) - 1;
    const int lo = radius, hi = radius + b; /* the tile's interior along an axis: [lo, hi) */
    for (int64_t s = i0; s < i1; s++) {
        const int64_t t = sel[s];
        const int *ax = PERMS[perm[t]];
        const int64_t s0 = stride[ax[0]], s1 = stride[ax[1]], s2 = stride[ax[2]];
        int64_t n1 = 0, n2 = 0;
        /* pass 1: each source spreads its weight along the first axis */
        for (int64_t e = starts[t]; e < starts[t + 1]; e++) {
            if (within && !within[row[e]]) continue;
            const int64_t k = pack[e];
            const int64_t c[3] = {k >> 42, (k >> 21) & mask, k & mask};
            const int64_t base = (c[0] * p + c[1]) * p + c[2];
            const int64_t ca = c[ax[0]];
            for (int i = -radius; i <= radius; i++) {
                const int64_t q = ca + i;
                if (q < lo || q >= hi) continue;
                const int64_t idx = base + i * s0;
                if (b1[idx] == 0.0) l1[n1++] = (int32_t)idx;
                b1[idx] += w[i + radius];
            }
        }
        /* pass 2: the touched cells along the second axis */
        for (int64_t j = 0; j < n1; j++) {
            const int64_t idx = l1[j];
            const double v = b1[idx];
            b1[idx] = 0.0;
            const int64_t ca = (idx / s1) % p;
            for (int i = -radius; i <= radius; i++) {
                const int64_t q = ca + i;
                if (q < lo || q >= hi) continue;
                const int64_t id2 = idx + i * s1;
                if (b2[id2] == 0.0) l2[n2++] = (int32_t)id2;
                b2[id2] += w[i + radius] * v;
            }
        }
        /* pass 3: the sums along the third axis, at the tile's voxels only */
        for (int64_t j = tstarts[t]; j < tstarts[t + 1]; j++) {
            const int64_t v = targets[j];
            const int16_t *c = tpos + 3 * v;
            const int64_t idx = ((int64_t)c[0] * p + c[1]) * p + c[2];
            double sum = 0.0;
            for (int i = -radius; i <= radius; i++) sum += w[i + radius] * b2[idx + i * s2];
            out[v] = sum;
        }
        for (int64_t j = 0; j < n2; j++) b2[l2[j]] = 0.0;
    }
    free(b1); free(b2); free(l1); free(l2);
    return 0;
}

/* The 6-neighbour table of voxels with sorted, distinct linear keys (a box with one empty cell of
 * margin, so a neighbour key never wraps): nbr[i, j] = the row of i's neighbour along +x, +y, +z
 * (j = 0, 1, 2) and -x, -y, -z (3, 4, 5), or -1. sx, sy: the key steps of x and y (z is 1). One
 * merge walk per axis. */
void lsm_neighbours(const int64_t *keys, int64_t n, int64_t sx, int64_t sy, int32_t *nbr) {
    for (int64_t i = 0; i < 6 * n; i++) nbr[i] = -1;
    for (int64_t i = 0; i + 1 < n; i++)
        if (keys[i + 1] == keys[i] + 1) { nbr[6 * i + 2] = (int32_t)(i + 1); nbr[6 * (i + 1) + 5] = (int32_t)i; }
    const int64_t step[2] = {sx, sy};
    for (int a = 0; a < 2; a++) {
        int64_t j = 0;
        for (int64_t i = 0; i < n; i++) {
            const int64_t q = keys[i] + step[a];
            while (j < n && keys[j] < q) j++;
            if (j == n) break;
            if (keys[j] == q) { nbr[6 * i + a] = (int32_t)j; nbr[6 * j + a + 3] = (int32_t)i; }
        }
    }
}

/* The sources of every tile (docs/methods.md §2.2): voxel i at coordinates loc[i] (>= 0) lies in
 * tile (loc + b) // b (tile indices >= 1, so every neighbour tile has indices >= 0) at rem =
 * (loc + b) % b, and is a source of its own tile and of each neighbour tile within radius of it
 * (per axis: the tile below when rem < radius, above when rem >= b - radius). lut maps a tile key
 * (over a box of tdims) to its slot (-1: no voxel there). Pass -1 (fill == -1): lut[own tile] = 1
 * (which tiles hold voxels). Pass 0: counts[slot * 27 + offset] += 1 per source, own[i], tpos[i]. Pass 1: with
 * starts (the exclusive prefix sums of counts, as cursors), writes slot, pack and row of every
 * source in the order (slot, offset, row) -- the offsets in the order of itertools.product((0, -1,
 * 1), repeat=3). Returns 0, or -1 if a tile key falls outside the table. */
int lsm_tile_sources(const int32_t *loc, int64_t n, int32_t b, int32_t radius, const int64_t *tdims,
                     int64_t *lut, int fill, int64_t *counts, int32_t *own, int16_t *tpos, int64_t *cursor,
                     int32_t *slot, int64_t *pack, int32_t *row) {
    static const int OFF[3] = {0, -1, 1};
    const int64_t d1 = tdims[1], d2 = tdims[2], cells = tdims[0] * tdims[1] * tdims[2];
    for (int64_t i = 0; i < n; i++) {
        int64_t t[3], r[3];
        for (int a = 0; a < 3; a++) {
            const int64_t c = (int64_t)loc[3 * i + a] + b;
            t[a] = c / b;
            r[a] = c - t[a] * b;
        }
        const int64_t key = (t[0] * d1 + t[1]) * d2 + t[2];
        if (key < 0 || key >= cells) return -1;
        if (fill < 0) { lut[key] = 1; continue; }
        if (!fill) {
            own[i] = (int32_t)lut[key];
            for (int a = 0; a < 3; a++) tpos[3 * i + a] = (int16_t)(r[a] + radius);
        }
        int ok[3][3];
        for (int a = 0; a < 3; a++) { ok[a][0] = 1; ok[a][1] = r[a] < radius; ok[a][2] = r[a] >= b - radius; }
        for (int ox = 0; ox < 3; ox++) {
            if (!ok[0][ox]) continue;
            for (int oy = 0; oy < 3; oy++) {
                if (!ok[1][oy]) continue;
                for (int oz = 0; oz < 3; oz++) {
                    if (!ok[2][oz]) continue;
                    const int64_t k2 = key + (OFF[ox] * d1 + OFF[oy]) * d2 + OFF[oz];
                    if (k2 < 0 || k2 >= cells) return -1;
                    const int64_t s = lut[k2];
                    if (s < 0) continue;
                    const int64_t c = s * 27 + (ox * 3 + oy) * 3 + oz;
                    if (!fill) { counts[c]++; continue; }
                    const int64_t at = cursor[c]++;
                    slot[at] = (int32_t)s;
                    const int64_t px = r[0] + radius - (int64_t)b * OFF[ox];
                    const int64_t py = r[1] + radius - (int64_t)b * OFF[oy];
                    const int64_t pz = r[2] + radius - (int64_t)b * OFF[oz];
                    pack[at] = (px << 42) | (py << 21) | pz;
                    row[at] = (int32_t)i;
                }
            }
        }
    }
    return 0;
}

/* Per tile, the number of distinct rows its sources fill along each axis: fill[3 t + a] = the
 * number of distinct (u, w) coordinate pairs of the other two axes (u < w), sources
 * starts[t]:starts[t + 1] at packed positions pack (21 bits per axis) in a grown tile of side p. */
int lsm_tile_fill(const int64_t *starts, const int64_t *pack, int64_t k, int32_t p, int64_t *fill) {
    const int64_t pp = (int64_t)p * p;
    uint8_t *seen = (uint8_t *)calloc((size_t)(3 * pp), 1);
    if (!seen) return -1;
    const int64_t mask = (1LL << 21) - 1;
    static const int UW[3][2] = {{1, 2}, {0, 2}, {0, 1}};
    for (int64_t t = 0; t < k; t++) {
        int64_t f[3] = {0, 0, 0};
        for (int64_t e = starts[t]; e < starts[t + 1]; e++) {
            const int64_t c[3] = {pack[e] >> 42, (pack[e] >> 21) & mask, pack[e] & mask};
            for (int a = 0; a < 3; a++) {
                uint8_t *s = seen + a * pp + c[UW[a][0]] * p + c[UW[a][1]];
                if (!*s) { *s = 1; f[a]++; }
            }
        }
        for (int a = 0; a < 3; a++) fill[3 * t + a] = f[a];
        for (int64_t e = starts[t]; e < starts[t + 1]; e++) {
            const int64_t c[3] = {pack[e] >> 42, (pack[e] >> 21) & mask, pack[e] & mask};
            for (int a = 0; a < 3; a++) seen[a * pp + c[UW[a][0]] * p + c[UW[a][1]]] = 0;
        }
    }
    free(seen);
    return 0;
}
