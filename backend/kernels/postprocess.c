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
