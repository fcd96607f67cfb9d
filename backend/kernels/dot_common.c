
#include <immintrin.h>
#include <stdint.h>

#define PF 4096 /* bytes ahead to prefetch */

int lsm_level(void) {
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f")) return 2;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return 1; /* every AVX2 CPU has F16C */
    return 0;
}

#define T512 __attribute__((target("avx512f,f16c,fma")))
#define T256 __attribute__((target("avx2,f16c,fma")))

T512 static inline __m512 ldh_512(const uint16_t *p) { return _mm512_cvtph_ps(_mm256_loadu_si256((const __m256i *)p)); }
T512 static inline __m512 ldf_512(const float *p) { return _mm512_loadu_ps(p); }
T512 static inline void stf_512(float *p, __m512 x) { _mm512_storeu_ps(p, x); }
T512 static inline __m512 fma_512(__m512 a, __m512 b, __m512 c) { return _mm512_fmadd_ps(a, b, c); }
T512 static inline __m512 add_512(__m512 a, __m512 b) { return _mm512_add_ps(a, b); }
T512 static inline __m512 zero_512(void) { return _mm512_setzero_ps(); }
T512 static inline float hsum_512(__m512 x) { return _mm512_reduce_add_ps(x); }
T512 static inline float h2f_512(uint16_t h) { return _cvtsh_ss(h); }

T256 static inline __m256 ldh_256(const uint16_t *p) { return _mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)p)); }
T256 static inline __m256 ldf_256(const float *p) { return _mm256_loadu_ps(p); }
T256 static inline void stf_256(float *p, __m256 x) { _mm256_storeu_ps(p, x); }
T256 static inline __m256 fma_256(__m256 a, __m256 b, __m256 c) { return _mm256_fmadd_ps(a, b, c); }
T256 static inline __m256 add_256(__m256 a, __m256 b) { return _mm256_add_ps(a, b); }
T256 static inline __m256 zero_256(void) { return _mm256_setzero_ps(); }
T256 static inline float hsum_256(__m256 x) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}
T256 static inline float h2f_256(uint16_t h) { return _cvtsh_ss(h); }
