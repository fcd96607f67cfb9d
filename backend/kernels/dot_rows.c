
/* y[i] = A[i] . w */
$T void lsm_mv16_$S(const uint16_t *A, int64_t lda, const float *w, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const uint16_t *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            c0 = fma_$S(ldh_$S(a + j), ldf_$S(w + j), c0);
            c1 = fma_$S(ldh_$S(a + j + $W), ldf_$S(w + j + $W), c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) s += h2f_$S(a[j]) * w[j];
        y[i] = s;
    }
}
$T void lsm_mv32_$S(const float *A, int64_t lda, const float *w, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const float *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            _mm_prefetch((const char *)(a + j + $W) + PF, _MM_HINT_T0);
            c0 = fma_$S(ldf_$S(a + j), ldf_$S(w + j), c0);
            c1 = fma_$S(ldf_$S(a + j + $W), ldf_$S(w + j + $W), c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) s += a[j] * w[j];
        y[i] = s;
    }
}
/* y[i] = |A[i]|^2 */
$T void lsm_ss16_$S(const uint16_t *A, int64_t lda, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const uint16_t *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            $V x0 = ldh_$S(a + j), x1 = ldh_$S(a + j + $W);
            c0 = fma_$S(x0, x0, c0);
            c1 = fma_$S(x1, x1, c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) { float x = h2f_$S(a[j]); s += x * x; }
        y[i] = s;
    }
}
$T void lsm_ss32_$S(const float *A, int64_t lda, float *y, int64_t r0, int64_t r1, int64_t d) {
    for (int64_t i = r0; i < r1; i++) {
        const float *a = A + i * lda;
        $V c0 = zero_$S(), c1 = zero_$S();
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            _mm_prefetch((const char *)(a + j + $W) + PF, _MM_HINT_T0);
            $V x0 = ldf_$S(a + j), x1 = ldf_$S(a + j + $W);
            c0 = fma_$S(x0, x0, c0);
            c1 = fma_$S(x1, x1, c1);
        }
        float s = hsum_$S(add_$S(c0, c1));
        for (; j < d; j++) s += a[j] * a[j];
        y[i] = s;
    }
}
/* y[i, c] = A[i] . wt[c], c < k: the row is read once (converted into tmp, d floats, for float16) */
$T static inline float dot_$S(const float *a, const float *w, int64_t d) {
    $V c0 = zero_$S(), c1 = zero_$S();
    int64_t j = 0;
    for (; j + 2 * $W <= d; j += 2 * $W) {
        c0 = fma_$S(ldf_$S(a + j), ldf_$S(w + j), c0);
        c1 = fma_$S(ldf_$S(a + j + $W), ldf_$S(w + j + $W), c1);
    }
    float s = hsum_$S(add_$S(c0, c1));
    for (; j < d; j++) s += a[j] * w[j];
    return s;
}
$T void lsm_mk16_$S(const uint16_t *A, int64_t lda, const float *wt, float *y, int64_t r0, int64_t r1, int64_t d,
                    int64_t k, float *tmp) {
    for (int64_t i = r0; i < r1; i++) {
        const uint16_t *a = A + i * lda;
        int64_t j = 0;
        for (; j + 2 * $W <= d; j += 2 * $W) {
            _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
            stf_$S(tmp + j, ldh_$S(a + j));
            stf_$S(tmp + j + $W, ldh_$S(a + j + $W));
        }
        for (; j < d; j++) tmp[j] = h2f_$S(a[j]);
        for (int64_t c = 0; c < k; c++) y[i * k + c] = dot_$S(tmp, wt + c * d, d);
    }
}
$T void lsm_mk32_$S(const float *A, int64_t lda, const float *wt, float *y, int64_t r0, int64_t r1, int64_t d,
                    int64_t k, float *tmp) {
    (void)tmp;
    for (int64_t i = r0; i < r1; i++) {
        const float *a = A + i * lda;
        for (int64_t j = 0; j < d; j += 16) _mm_prefetch((const char *)(a + j) + PF, _MM_HINT_T0);
        for (int64_t c = 0; c < k; c++) y[i * k + c] = dot_$S(a, wt + c * d, d);
    }
}
