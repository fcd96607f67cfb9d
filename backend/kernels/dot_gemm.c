
#include <string.h>
#define KC 768
#define MRS 8 /* rows per micro-panel for up to 48 columns; 6 for 64 (24 accumulators of 32 registers) */

#define MICRO(NV, M)                                                                                \
T512 static void micro_##NV(const float *a, int64_t lda, const float *wp, int64_t ldw, int64_t kc,     \
                            float *y, int64_t ldy, int64_t rows, int64_t cols, int acc_in) {          \
    __m512 acc[M][NV];                                                                              \
    for (int r = 0; r < M; r++) for (int v = 0; v < NV; v++) {                                     \
        int64_t left = cols - 16 * v;                                                               \
        __mmask16 mk = left >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << left) - 1);              \
        acc[r][v] = (acc_in && r < rows) ? _mm512_maskz_loadu_ps(mk, y + r * ldy + 16 * v) : _mm512_setzero_ps(); \
    }                                                                                               \
    for (int64_t j = 0; j < kc; j++) {                                                              \
        if ((j & 15) == 0)                                                                          \
            for (int r = 0; r < M; r++) _mm_prefetch((const char *)(a + (r + M) * lda + j), _MM_HINT_T0); \
        __m512 w[NV];                                                                               \
        for (int v = 0; v < NV; v++) w[v] = _mm512_loadu_ps(wp + j * ldw + 16 * v);                 \
        for (int r = 0; r < M; r++) {                                                               \
            __m512 b = _mm512_set1_ps(a[r * lda + j]);                                              \
            for (int v = 0; v < NV; v++) acc[r][v] = _mm512_fmadd_ps(b, w[v], acc[r][v]);          \
        }                                                                                           \
    }                                                                                               \
    for (int r = 0; r < rows; r++)                                                                  \
        for (int v = 0; v < NV; v++) {                                                              \
            int64_t left = cols - 16 * v;                                                           \
            if (left >= 16) _mm512_storeu_ps(y + r * ldy + 16 * v, acc[r][v]);                      \
            else if (left > 0) _mm512_mask_storeu_ps(y + r * ldy + 16 * v, (__mmask16)((1u << left) - 1), acc[r][v]); \
        }                                                                                           \
}
MICRO(1, MRS) MICRO(2, MRS) MICRO(3, MRS) MICRO(4, 6)

/* y (rows, k) = a (rows, d; stride lda) @ W, wp = W zero-padded to (d, kp); pad: MRS * KC floats */
T512 static void panel_512(const float *a, int64_t lda, const float *wp, int64_t kp, int64_t d, float *y, int64_t k,
                           int64_t rows, float *pad) {
    for (int64_t c = 0; c < k; c += 64) {
        int64_t cols = k - c < 64 ? k - c : 64;
        int nv = (int)((cols + 15) / 16);
        int64_t mr = nv == 4 ? 6 : MRS;
        for (int64_t j0 = 0; j0 < d; j0 += KC) {
            int64_t kc = d - j0 < KC ? d - j0 : KC;
            const float *wc = wp + j0 * kp + c;
            for (int64_t i = 0; i < rows; i += mr) {
                int64_t m = rows - i < mr ? rows - i : mr;
                const float *ai = a + i * lda + j0;
                int64_t la = lda;
                if (m < mr) { /* the last rows, zero-padded to a full micro-panel */
                    memset(pad, 0, sizeof(float) * mr * kc);
                    for (int64_t r = 0; r < m; r++) memcpy(pad + r * kc, ai + r * lda, sizeof(float) * kc);
                    ai = pad; la = kc;
                }
                float *yc = y + i * k + c;
                switch (nv) {
                    case 1: micro_1(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                    case 2: micro_2(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                    case 3: micro_3(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                    default: micro_4(ai, la, wc, kp, kc, yc, k, m, cols, j0 > 0); break;
                }
            }
        }
    }
}
T512 void lsm_mm16_512(const uint16_t *A, int64_t lda, const float *wp, int64_t kp, float *y, int64_t r0, int64_t r1,
                       int64_t d, int64_t k, float *buf, int64_t rb, float *pad) {
    for (int64_t s = r0; s < r1; s += rb) {
        int64_t rows = r1 - s < rb ? r1 - s : rb;
        for (int64_t i = 0; i < rows; i++) {
            const uint16_t *a = A + (s + i) * lda;
            float *o = buf + i * d;
            int64_t j = 0;
            for (; j + 32 <= d; j += 32) {
                _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
                _mm512_storeu_ps(o + j, ldh_512(a + j));
                _mm512_storeu_ps(o + j + 16, ldh_512(a + j + 16));
            }
            for (; j < d; j++) o[j] = h2f_512(a[j]);
        }
        panel_512(buf, d, wp, kp, d, y + s * k, k, rows, pad);
    }
}
T512 void lsm_mm32_512(const float *A, int64_t lda, const float *wp, int64_t kp, float *y, int64_t r0, int64_t r1,
                       int64_t d, int64_t k, float *buf, int64_t rb, float *pad) {
    (void)buf; (void)rb;
    panel_512(A + r0 * lda, lda, wp, kp, d, y + r0 * k, k, r1 - r0, pad);
}
