/* Fused multiresolution hash encoding (Instant-NGP) for CPUs: hash, gather and trilinear weights in
 * one pass per level, and a backward that recomputes corners and weights from the points instead of
 * storing them.  Built and loaded at first use by nerfslam/mapping/nerf/hashgrid_fused.py.
 *
 * Shapes (row-major, contiguous):
 *   points (N, 3) in [0, 1] (clamped here), table (rows, F), grad_out and out (N, L * F), each
 *   level task reading or writing its F columns in place (faster than a level-major out and a
 *   transpose: 31 against 34 ms for 4096 rays x 48 samples on two cores),
 *   resolution (L,) cells per axis, offset (L + 1,) first table row of each level, dense (L,) 1 when
 *   the level is indexed densely ((R + 1)^3 <= its rows) and 0 when hashed (rows a power of two).
 *
 * Threads: the table passes run one level per task, so every task owns a disjoint slice of the table
 * (no atomics in the backward) and that slice stays in the last-level cache while all points visit
 * it.  Levels are handed out finest first (they are the slowest: random reads into the largest
 * slices).  A task's result does not depend on the thread count, so neither does the table gradient.
 *
 * Each table type T comes with the type G of out and grad_out: T itself, or for float tables also
 * bfloat16 (uint16_t bits), which the MLPs compute in.  Rounding to bfloat16 here (to nearest, ties
 * to even, as torch does) saves the cast of the features and of their gradient, and halves the
 * memory the level passes stride through.
 *
 * On x86-64 CPUs with AVX-512, float tables with two features per level (the default grid) run the
 * forward and the point gradient 16 points at a time (forward_level_avx512 and
 * backward_points_level_avx512 below; forward 23 against 31 ms for 4096 rays x 48 samples on two
 * cores), with the same operations in the same order as the scalar loops, so their results are
 * bit-identical to them.  They read the points as coordinate planes, made once per call
 * (coordinate_planes).  The table backward computes corners and weights 8 points at a time on
 * either vector path and scatter-adds them point by point in the scalar loop's order
 * (backward_table_level_avx2). */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#else
/* Built without OpenMP (a compiler lacking it): the pragmas are ignored and everything runs on one thread. */
static int omp_get_thread_num(void) { return 0; }
#endif

/* The per-point helpers must inline so that the F == 2 calls get a constant feature count. */
#define INLINE static inline __attribute__((always_inline))

/* Points ahead whose corner rows are prefetched: the gathers and scatters are random accesses into a
 * level slice larger than L2, and without prefetching the loops mostly wait on them (2-3x slower). */
#define PREFETCH_AHEAD 32

#define PRIME_Y 2654435761ULL
#define PRIME_Z 805459861ULL

typedef struct {
    int64_t res, offset, stride_y, stride_z;
    uint64_t mask;
    int dense;
} level_t;

static level_t make_level(const int64_t *resolution, const int64_t *offset, const uint8_t *dense, int64_t l) {
    level_t lv;
    lv.res = resolution[l];
    lv.offset = offset[l];
    lv.stride_y = lv.res + 1;
    lv.stride_z = lv.stride_y * lv.stride_y;
    lv.mask = (uint64_t)(offset[l + 1] - offset[l] - 1);
    lv.dense = dense[l];
    return lv;
}

/* The points (n, 3) as three coordinate planes x[n], y[n], z[n] (malloc'd; NULL when out of memory):
 * the vector paths load 8 or 16 consecutive coordinates of a plane where points would need a gather
 * per coordinate, and do so once per level.  A forward at 196608 points, float32 table, AVX2: 25 %
 * faster to bfloat16 features, 19 % to float32 ones (interleaved in one process, 2-core EPYC). */
static float *coordinate_planes(const float *points, int64_t n) {
    float *planes = (float *)malloc((size_t)(3 * n) * sizeof(float));
    if (planes != NULL)
        for (int64_t i = 0; i < n; i++)
            for (int a = 0; a < 3; a++) planes[a * n + i] = points[3 * i + a];
    return planes;
}

#define NO_PLANES(points, n) ((float *)NULL)

INLINE float bf16_to_f32(uint16_t h) {
    uint32_t bits = (uint32_t)h << 16;
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

INLINE uint16_t f32_to_bf16(float f) {
    uint32_t bits;
    memcpy(&bits, &f, sizeof bits);
    if ((bits & 0x7fffffffu) > 0x7f800000u) return 0x7fc0; /* NaN */
    return (uint16_t)((bits + 0x7fffu + ((bits >> 16) & 1u)) >> 16);
}

#define AS_IS(x) (x)

/* Generates the kernels for table type T with out/grad_out type G, read by LOAD and written by STORE.
 * SIMD_FORWARD(path, planes, table, out, n, l, num_levels, lv) and SIMD_BACKWARD_POINTS(path,
 * planes, table, grad_out, grad_points, n, l, num_levels, lv) do a level for a leading run of points
 * on the vector path simd_serves() chose and return how many (0: none, the scalar loop does all);
 * PLANES(points, n) gives them the points as coordinate planes (NO_PLANES: no vector path). */
#define HASHGRID_KERNELS(T, G, LOAD, STORE, SUFFIX, SIMD_FORWARD, SIMD_BACKWARD_TABLE, SIMD_BACKWARD_POINTS, PLANES) \
    INLINE T clamp01_##SUFFIX(T v) { return v < (T)0 ? (T)0 : (v > (T)1 ? (T)1 : v); }                     \
                                                                                                           \
    /* Cell corner index along one axis and the fraction within the cell.  NaN maps to corner 0 and        \
     * keeps a NaN fraction, so NaN points give NaN features instead of reading out of bounds. */          \
    INLINE int64_t axis_##SUFFIX(T p, int64_t res, T *frac) {                                              \
        T s = p * (T)res;                                                                                  \
        int64_t c = s >= (T)0 ? (int64_t)s : 0;                                                            \
        if (c > res - 1) c = res - 1;                                                                      \
        *frac = s - (T)c;                                                                                  \
        return c;                                                                                          \
    }                                                                                                      \
                                                                                                           \
    /* Rows of the 8 cell corners (bit 0: +x, bit 1: +y, bit 2: +z) and the fractions (wx, wy, wz). */     \
    INLINE void corners_##SUFFIX(const T *p, const level_t *lv, int64_t row[8], T frac[3]) {               \
        int64_t cx = axis_##SUFFIX(clamp01_##SUFFIX(p[0]), lv->res, &frac[0]);                             \
        int64_t cy = axis_##SUFFIX(clamp01_##SUFFIX(p[1]), lv->res, &frac[1]);                             \
        int64_t cz = axis_##SUFFIX(clamp01_##SUFFIX(p[2]), lv->res, &frac[2]);                             \
        if (lv->dense) {                                                                                   \
            int64_t base = lv->offset + cx + cy * lv->stride_y + cz * lv->stride_z;                        \
            for (int c = 0; c < 8; c++)                                                                    \
                row[c] = base + (c & 1) + ((c >> 1) & 1) * lv->stride_y + (c >> 2) * lv->stride_z;         \
        } else {                                                                                           \
            uint64_t hx[2] = {(uint64_t)cx, (uint64_t)cx + 1};                                             \
            uint64_t hy[2] = {(uint64_t)cy * PRIME_Y, ((uint64_t)cy + 1) * PRIME_Y};                       \
            uint64_t hz[2] = {(uint64_t)cz * PRIME_Z, ((uint64_t)cz + 1) * PRIME_Z};                       \
            for (int c = 0; c < 8; c++)                                                                    \
                row[c] = lv->offset +                                                                      \
                         (int64_t)((hx[c & 1] ^ hy[(c >> 1) & 1] ^ hz[c >> 2]) & lv->mask);                \
        }                                                                                                  \
    }                                                                                                      \
                                                                                                           \
    INLINE void weights_##SUFFIX(const T f[3], T w[8]) {                                                   \
        T gx[2] = {(T)1 - f[0], f[0]}, gy[2] = {(T)1 - f[1], f[1]}, gz[2] = {(T)1 - f[2], f[2]};           \
        for (int c = 0; c < 8; c++) w[c] = gx[c & 1] * gy[(c >> 1) & 1] * gz[c >> 2];                      \
    }                                                                                                      \
                                                                                                           \
    /* Requests the rows of point i + PREFETCH_AHEAD of this level, for reading or for writing. */         \
    INLINE void prefetch_##SUFFIX(const T *points, int64_t n, int64_t i, const level_t *lv, const T *base, \
                                  int64_t F, int write) {                                                  \
        if (i + PREFETCH_AHEAD >= n) return;                                                               \
        int64_t row[8];                                                                                    \
        T frac[3];                                                                                         \
        corners_##SUFFIX(points + 3 * (i + PREFETCH_AHEAD), lv, row, frac);                                \
        for (int c = 0; c < 8; c++) {                                                                      \
            if (write) __builtin_prefetch(base + row[c] * F, 1, 1);                                        \
            else __builtin_prefetch(base + row[c] * F, 0, 1);                                              \
        }                                                                                                  \
    }                                                                                                      \
                                                                                                           \
    /* F is a parameter so that the call with the literal 2 is specialised by inlining. */                 \
    INLINE void forward_level_##SUFFIX(const T *points, const T *table, G *out, int64_t n, int64_t l,      \
                                       int64_t num_levels, const level_t *lv, const int64_t F) {           \
        for (int64_t i = 0; i < n; i++) {                                                                  \
            int64_t row[8];                                                                                \
            T frac[3], w[8];                                                                               \
            prefetch_##SUFFIX(points, n, i, lv, table, F, 0);                                              \
            corners_##SUFFIX(points + 3 * i, lv, row, frac);                                               \
            weights_##SUFFIX(frac, w);                                                                     \
            G *o = out + (i * num_levels + l) * F;                                                         \
            for (int64_t f = 0; f < F; f++) {                                                              \
                T acc = 0;                                                                                 \
                for (int c = 0; c < 8; c++) acc += w[c] * table[row[c] * F + f];                           \
                o[f] = STORE(acc);                                                                         \
            }                                                                                              \
        }                                                                                                  \
    }                                                                                                      \
                                                                                                           \
    void hashgrid_forward_##SUFFIX(const T *points, const T *table, const int64_t *resolution,             \
                                   const int64_t *offset, const uint8_t *dense, int64_t n,                 \
                                   int64_t num_levels, int64_t F, int num_threads, G *out) {               \
        int simd = simd_serves(F, offset[num_levels], num_levels);                                         \
        float *planes = simd ? PLANES(points, n) : NULL;                                                   \
        if (planes == NULL) simd = SIMD_SCALAR;                                                            \
        _Pragma("omp parallel for schedule(dynamic, 1) num_threads(num_threads)")                          \
        for (int64_t j = 0; j < num_levels; j++) {                                                         \
            int64_t l = num_levels - 1 - j;                                                                \
            level_t lv = make_level(resolution, offset, dense, l);                                         \
            int64_t done = simd ? SIMD_FORWARD(simd, planes, table, out, n, l, num_levels, &lv) : 0;       \
            const T *rest = points + 3 * done;                                                             \
            G *rest_out = out + done * num_levels * F;                                                     \
            if (F == 2) forward_level_##SUFFIX(rest, table, rest_out, n - done, l, num_levels, &lv, 2);    \
            else forward_level_##SUFFIX(rest, table, rest_out, n - done, l, num_levels, &lv, F);           \
        }                                                                                                  \
        free(planes);                                                                                      \
    }                                                                                                      \
                                                                                                           \
    INLINE void backward_level_##SUFFIX(const T *points, const G *grad_out, T *grad_table, int64_t n,      \
                                        int64_t l, int64_t num_levels, const level_t *lv,                  \
                                        const int64_t F) {                                                 \
        for (int64_t i = 0; i < n; i++) {                                                                  \
            int64_t row[8];                                                                                \
            T frac[3], w[8];                                                                               \
            prefetch_##SUFFIX(points, n, i, lv, grad_table, F, 1);                                         \
            corners_##SUFFIX(points + 3 * i, lv, row, frac);                                               \
            weights_##SUFFIX(frac, w);                                                                     \
            const G *g = grad_out + (i * num_levels + l) * F;                                              \
            for (int c = 0; c < 8; c++)                                                                    \
                for (int64_t f = 0; f < F; f++) grad_table[row[c] * F + f] += w[c] * (T)LOAD(g[f]);        \
        }                                                                                                  \
    }                                                                                                      \
                                                                                                           \
    /* Writes d loss / d table into grad_table (rows, F); each level task zeroes its own slice first. */   \
    void hashgrid_backward_table_##SUFFIX(const T *points, const G *grad_out,                              \
                                          const int64_t *resolution, const int64_t *offset,                \
                                          const uint8_t *dense, int64_t n, int64_t num_levels,             \
                                          int64_t F, int num_threads, T *grad_table) {                     \
        int simd = simd_serves(F, offset[num_levels], num_levels);                                         \
        float *planes = simd ? PLANES(points, n) : NULL;                                                   \
        if (planes == NULL) simd = SIMD_SCALAR;                                                            \
        _Pragma("omp parallel for schedule(dynamic, 1) num_threads(num_threads)")                          \
        for (int64_t j = 0; j < num_levels; j++) {                                                         \
            int64_t l = num_levels - 1 - j;                                                                \
            level_t lv = make_level(resolution, offset, dense, l);                                         \
            memset(grad_table + offset[l] * F, 0, (size_t)((offset[l + 1] - offset[l]) * F) * sizeof(T));  \
            int64_t done = simd ? SIMD_BACKWARD_TABLE(planes, grad_out, grad_table, n, l, num_levels, &lv) : 0; \
            const T *rest = points + 3 * done;                                                             \
            const G *rest_grad = grad_out + done * num_levels * F;                                         \
            if (F == 2) backward_level_##SUFFIX(rest, rest_grad, grad_table, n - done, l, num_levels, &lv, 2); \
            else backward_level_##SUFFIX(rest, rest_grad, grad_table, n - done, l, num_levels, &lv, F);    \
        }                                                                                                  \
        free(planes);                                                                                      \
    }                                                                                                      \
                                                                                                           \
    INLINE void backward_points_level_##SUFFIX(                                                            \
        const T *points, const T *table, const G *grad_out, T *grad_points, int64_t n, int64_t l,          \
        int64_t num_levels, const level_t *lv, const int64_t F) {                                          \
        for (int64_t i = 0; i < n; i++) {                                                                  \
            const T *p = points + 3 * i;                                                                   \
            int64_t row[8];                                                                                \
            T frac[3];                                                                                     \
            prefetch_##SUFFIX(points, n, i, lv, table, F, 0);                                              \
            corners_##SUFFIX(p, lv, row, frac);                                                            \
            T gx[2] = {(T)1 - frac[0], frac[0]}, gy[2] = {(T)1 - frac[1], frac[1]};                        \
            T gz[2] = {(T)1 - frac[2], frac[2]}, sign[2] = {(T)-1, (T)1};                                  \
            const G *g = grad_out + (i * num_levels + l) * F;                                              \
            T d[3] = {0, 0, 0};                                                                            \
            for (int c = 0; c < 8; c++) {                                                                  \
                int bx = c & 1, by = (c >> 1) & 1, bz = c >> 2;                                            \
                T gv = 0;                                                                                  \
                for (int64_t f = 0; f < F; f++) gv += (T)LOAD(g[f]) * table[row[c] * F + f];              \
                d[0] += sign[bx] * gy[by] * gz[bz] * gv;                                                   \
                d[1] += gx[bx] * sign[by] * gz[bz] * gv;                                                   \
                d[2] += gx[bx] * gy[by] * sign[bz] * gv;                                                   \
            }                                                                                              \
            /* d frac / d p = res inside the cube; the clamp passes no gradient outside it. */             \
            for (int k = 0; k < 3; k++)                                                                    \
                if (p[k] >= (T)0 && p[k] <= (T)1) grad_points[3 * i + k] += d[k] * (T)lv->res;             \
        }                                                                                                  \
    }                                                                                                      \
                                                                                                           \
    /* Adds d loss / d points into grad_partial (num_threads, N, 3), zeroed by the caller, which sums      \
     * it over threads: level tasks would otherwise race on the same point rows. */                        \
    void hashgrid_backward_points_##SUFFIX(const T *points, const T *table, const G *grad_out,             \
                                           const int64_t *resolution, const int64_t *offset,               \
                                           const uint8_t *dense, int64_t n, int64_t num_levels,            \
                                           int64_t F, int num_threads, T *grad_partial) {                  \
        int simd = simd_serves(F, offset[num_levels], num_levels);                                         \
        float *planes = simd ? PLANES(points, n) : NULL;                                                   \
        if (planes == NULL) simd = SIMD_SCALAR;                                                            \
        _Pragma("omp parallel num_threads(num_threads)")                                                   \
        {                                                                                                  \
            T *mine = grad_partial + (int64_t)omp_get_thread_num() * n * 3;                                \
            _Pragma("omp for schedule(dynamic, 1)")                                                        \
            for (int64_t j = 0; j < num_levels; j++) {                                                     \
                int64_t l = num_levels - 1 - j;                                                            \
                level_t lv = make_level(resolution, offset, dense, l);                                     \
                int64_t done = simd ? SIMD_BACKWARD_POINTS(simd, planes, table, grad_out, mine, n, l,      \
                                                           num_levels, &lv) : 0;                           \
                const T *rest = points + 3 * done;                                                         \
                const G *rest_grad = grad_out + done * num_levels * F;                                     \
                if (F == 2)                                                                                \
                    backward_points_level_##SUFFIX(rest, table, rest_grad, mine + 3 * done, n - done, l,   \
                                                   num_levels, &lv, 2);                                    \
                else                                                                                       \
                    backward_points_level_##SUFFIX(rest, table, rest_grad, mine + 3 * done, n - done, l,   \
                                                   num_levels, &lv, F);                                    \
            }                                                                                              \
        }                                                                                                  \
        free(planes);                                                                                      \
    }

/* ---- AVX-512 and AVX2 forward and point gradient (x86-64, GCC or clang; chosen at run time) ---- */

/* Points ahead whose corner rows the vector kernels prefetch: a multiple of their 16 and 8. */
#define SIMD_PREFETCH_AHEAD 64

/* The vector paths, narrowest first: a request caps the path at one of them. */
#define SIMD_SCALAR 0
#define SIMD_AVX2 1
#define SIMD_AVX512 2

static int simd_requested = SIMD_AVX512;

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define SIMD_TARGET __attribute__((target("avx512f")))

/* Rows (8 x 16 lanes, as in corners_f32) and fractions (3 x 16) of points i .. i + 16 of the
 * coordinate planes (see coordinate_planes) of n points. */
SIMD_TARGET INLINE void corners16(const float *planes, int64_t n, int64_t i, const level_t *lv, __m512i row[8],
                                  __m512 frac[3]) {
    const __m512i one = _mm512_set1_epi32(1);
    const __m512 zero_f = _mm512_setzero_ps(), one_f = _mm512_set1_ps(1.0f), res = _mm512_set1_ps((float)lv->res);
    __m512i c[3];
    for (int a = 0; a < 3; a++) {
        __m512 v = _mm512_loadu_ps(planes + a * n + i);
        /* max/min return their second operand for NaN: NaN stays NaN, as in clamp01_f32. */
        v = _mm512_min_ps(one_f, _mm512_max_ps(zero_f, v));
        __m512 s = _mm512_mul_ps(v, res);
        /* NaN converts to INT_MIN and clamps to corner 0, keeping a NaN fraction, as axis_f32 does. */
        c[a] = _mm512_min_epi32(_mm512_max_epi32(_mm512_cvttps_epi32(s), _mm512_setzero_si512()),
                                _mm512_set1_epi32((int)(lv->res - 1)));
        frac[a] = _mm512_sub_ps(s, _mm512_cvtepi32_ps(c[a]));
    }
    const __m512i offset = _mm512_set1_epi32((int)lv->offset);
    if (lv->dense) {
        const __m512i sy = _mm512_set1_epi32((int)lv->stride_y), sz = _mm512_set1_epi32((int)lv->stride_z);
        __m512i base = _mm512_add_epi32(_mm512_add_epi32(offset, c[0]),
                                        _mm512_add_epi32(_mm512_mullo_epi32(c[1], sy), _mm512_mullo_epi32(c[2], sz)));
        for (int k = 0; k < 8; k++) {
            __m512i r = base;
            if (k & 1) r = _mm512_add_epi32(r, one);
            if (k & 2) r = _mm512_add_epi32(r, sy);
            if (k & 4) r = _mm512_add_epi32(r, sz);
            row[k] = r;
        }
    } else {
        /* The low 32 bits of the 64-bit hash: the mask keeps fewer. */
        const __m512i py = _mm512_set1_epi32((int)(uint32_t)PRIME_Y), pz = _mm512_set1_epi32((int)(uint32_t)PRIME_Z);
        const __m512i mask = _mm512_set1_epi32((int)lv->mask);
        __m512i hx[2] = {c[0], _mm512_add_epi32(c[0], one)};
        __m512i hy[2] = {_mm512_mullo_epi32(c[1], py), _mm512_mullo_epi32(_mm512_add_epi32(c[1], one), py)};
        __m512i hz[2] = {_mm512_mullo_epi32(c[2], pz), _mm512_mullo_epi32(_mm512_add_epi32(c[2], one), pz)};
        for (int k = 0; k < 8; k++) {
            __m512i h = _mm512_xor_si512(_mm512_xor_si512(hx[k & 1], hy[(k >> 1) & 1]), hz[k >> 2]);
            row[k] = _mm512_add_epi32(offset, _mm512_and_si512(h, mask));
        }
    }
}

/* bfloat16 bits of x (to nearest, ties to even; NaN -> 0x7fc0, as f32_to_bf16) in the low 16 bits. */
SIMD_TARGET INLINE __m512i bf16_bits16(__m512 x) {
    __m512i b = _mm512_castps_si512(x);
    __m512i round = _mm512_add_epi32(_mm512_set1_epi32(0x7fff), _mm512_and_si512(_mm512_srli_epi32(b, 16), _mm512_set1_epi32(1)));
    __m512i r = _mm512_srli_epi32(_mm512_add_epi32(b, round), 16);
    __mmask16 nan = _mm512_cmpgt_epi32_mask(_mm512_and_si512(b, _mm512_set1_epi32(0x7fffffff)), _mm512_set1_epi32(0x7f800000));
    return _mm512_mask_mov_epi32(r, nan, _mm512_set1_epi32(0x7fc0));
}

/* Features 0 and 1 (16 lanes each) of the table rows in row. */
SIMD_TARGET INLINE void gather16(const float *table, __m512i row, __m512 *f0, __m512 *f1) {
    const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
    /* A row's two features as one double: 8 lanes per gather. */
    __m512 lo = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_castsi512_si256(row), (const double *)table, 8));
    __m512 hi = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_extracti64x4_epi64(row, 1), (const double *)table, 8));
    *f0 = _mm512_permutex2var_ps(lo, even, hi);
    *f1 = _mm512_permutex2var_ps(lo, _mm512_add_epi32(even, _mm512_set1_epi32(1)), hi);
}

/* Requests the corner rows of points i .. i + 16 of this level. */
SIMD_TARGET INLINE void prefetch16(const float *planes, int64_t n, int64_t i, const level_t *lv, const float *table) {
    __m512i row[8];
    __m512 unused[3];
    int32_t rows[16] __attribute__((aligned(64)));
    corners16(planes, n, i, lv, row, unused);
    for (int k = 0; k < 8; k++) {
        _mm512_store_si512(rows, row[k]);
        for (int q = 0; q < 16; q++) __builtin_prefetch(table + (int64_t)rows[q] * 2, 0, 1);
    }
}

/* forward_level_f32 (bf16_out 0, out float) or forward_level_f32_bf16 (1, out uint16_t bits) for
 * F == 2 and the points [0, n - n % 16); returns how many points it did. */
SIMD_TARGET static int64_t forward_level_avx512(const float *planes, const float *table, void *out, int64_t n, int64_t l,
                                                int64_t num_levels, const level_t *lv, int bf16_out) {
    const __m512 one = _mm512_set1_ps(1.0f);
    int64_t blocks = n / 16;
    for (int64_t b = 0; b < blocks; b++) {
        if (b + SIMD_PREFETCH_AHEAD / 16 < blocks) prefetch16(planes, n, 16 * b + SIMD_PREFETCH_AHEAD, lv, table);
        __m512i row[8];
        __m512 f[3];
        corners16(planes, n, 16 * b, lv, row, f);
        __m512 gx[2] = {_mm512_sub_ps(one, f[0]), f[0]}, gy[2] = {_mm512_sub_ps(one, f[1]), f[1]};
        __m512 gz[2] = {_mm512_sub_ps(one, f[2]), f[2]};
        __m512 acc0 = _mm512_setzero_ps(), acc1 = _mm512_setzero_ps();
        for (int k = 0; k < 8; k++) {
            __m512 w = _mm512_mul_ps(_mm512_mul_ps(gx[k & 1], gy[(k >> 1) & 1]), gz[k >> 2]), t0, t1;
            gather16(table, row[k], &t0, &t1);
            acc0 = _mm512_add_ps(acc0, _mm512_mul_ps(w, t0));
            acc1 = _mm512_add_ps(acc1, _mm512_mul_ps(w, t1));
        }
        /* 16 stores of a point's two features: a vector scatter is slower here. */
        int64_t first = (16 * b * num_levels + l) * 2, stride = num_levels * 2;
        if (bf16_out) {
            uint32_t pair[16] __attribute__((aligned(64)));
            _mm512_store_si512(pair, _mm512_or_si512(bf16_bits16(acc0), _mm512_slli_epi32(bf16_bits16(acc1), 16)));
            for (int q = 0; q < 16; q++) memcpy((uint16_t *)out + first + q * stride, &pair[q], 4);
        } else {
            float pair[32] __attribute__((aligned(64)));
            _mm512_store_ps(pair, _mm512_permutex2var_ps(acc0, _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0), acc1));
            _mm512_store_ps(pair + 16, _mm512_permutex2var_ps(acc0, _mm512_set_epi32(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8), acc1));
            for (int q = 0; q < 16; q++) memcpy((float *)out + first + q * stride, &pair[2 * q], 8);
        }
    }
    return 16 * blocks;
}

/* backward_points_level_f32 (bf16_grad 0, grad_out float) or _f32_bf16 (1, uint16_t bits) for F == 2
 * and the points [0, n - n % 16); returns how many points it did. */
SIMD_TARGET static int64_t backward_points_level_avx512(const float *planes, const float *table, const void *grad_out,
                                                        float *grad_points, int64_t n, int64_t l, int64_t num_levels,
                                                        const level_t *lv, int bf16_grad) {
    const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    const __m512i out_row = _mm512_mullo_epi32(lane, _mm512_set1_epi32((int)num_levels));
    const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f), res = _mm512_set1_ps((float)lv->res);
    const __m512 sign[2] = {_mm512_set1_ps(-1.0f), one};
    int64_t blocks = n / 16;
    for (int64_t b = 0; b < blocks; b++) {
        if (b + SIMD_PREFETCH_AHEAD / 16 < blocks) prefetch16(planes, n, 16 * b + SIMD_PREFETCH_AHEAD, lv, table);
        __m512i row[8];
        __m512 f[3], g0, g1;
        corners16(planes, n, 16 * b, lv, row, f);
        int64_t first = (16 * b * num_levels + l) * 2;
        if (bf16_grad) {
            __m512i bits = _mm512_i32gather_epi32(out_row, (const int *)((const uint16_t *)grad_out + first), 4);
            g0 = _mm512_castsi512_ps(_mm512_slli_epi32(bits, 16));
            g1 = _mm512_castsi512_ps(_mm512_and_si512(bits, _mm512_set1_epi32((int)0xffff0000u)));
        } else {
            /* the 16 points' gradient pairs are rows num_levels pairs apart */
            gather16((const float *)grad_out + first, out_row, &g0, &g1);
        }
        __m512 gx[2] = {_mm512_sub_ps(one, f[0]), f[0]}, gy[2] = {_mm512_sub_ps(one, f[1]), f[1]};
        __m512 gz[2] = {_mm512_sub_ps(one, f[2]), f[2]};
        __m512 d0 = zero, d1 = zero, d2 = zero;
        for (int k = 0; k < 8; k++) {
            int bx = k & 1, by = (k >> 1) & 1, bz = k >> 2;
            __m512 t0, t1;
            gather16(table, row[k], &t0, &t1);
            __m512 gv = _mm512_add_ps(_mm512_add_ps(zero, _mm512_mul_ps(g0, t0)), _mm512_mul_ps(g1, t1));
            d0 = _mm512_add_ps(d0, _mm512_mul_ps(_mm512_mul_ps(_mm512_mul_ps(sign[bx], gy[by]), gz[bz]), gv));
            d1 = _mm512_add_ps(d1, _mm512_mul_ps(_mm512_mul_ps(_mm512_mul_ps(gx[bx], sign[by]), gz[bz]), gv));
            d2 = _mm512_add_ps(d2, _mm512_mul_ps(_mm512_mul_ps(_mm512_mul_ps(gx[bx], gy[by]), sign[bz]), gv));
        }
        float d[3][16] __attribute__((aligned(64)));
        _mm512_store_ps(d[0], _mm512_mul_ps(d0, res));
        _mm512_store_ps(d[1], _mm512_mul_ps(d1, res));
        _mm512_store_ps(d[2], _mm512_mul_ps(d2, res));
        /* As the scalar loop: the clamp passes no gradient outside the cube. */
        for (int q = 0; q < 16; q++)
            for (int a = 0; a < 3; a++) {
                float p = planes[a * n + 16 * b + q];
                if (p >= 0.0f && p <= 1.0f) grad_points[3 * (16 * b + q) + a] += d[a][q];
            }
    }
    return 16 * blocks;
}

/* ---- AVX2 forward and point gradient: the same steps as the AVX-512 ones, 8 lanes at a time ---- */
#define AVX2_TARGET __attribute__((target("avx2,fma")))

/* Rows (8 x 8 lanes) and fractions (3 x 8) of points i .. i + 8, as corners16 for 8 lanes. */
AVX2_TARGET INLINE void corners8(const float *planes, int64_t n, int64_t i, const level_t *lv, __m256i row[8],
                                 __m256 frac[3]) {
    const __m256i one = _mm256_set1_epi32(1);
    const __m256 zero_f = _mm256_setzero_ps(), one_f = _mm256_set1_ps(1.0f), res = _mm256_set1_ps((float)lv->res);
    __m256i c[3];
    for (int a = 0; a < 3; a++) {
        __m256 v = _mm256_loadu_ps(planes + a * n + i);
        /* max/min return their second operand for NaN: NaN stays NaN, as in clamp01_f32. */
        v = _mm256_min_ps(one_f, _mm256_max_ps(zero_f, v));
        __m256 s = _mm256_mul_ps(v, res);
        /* NaN converts to INT_MIN and clamps to corner 0, keeping a NaN fraction, as axis_f32 does. */
        c[a] = _mm256_min_epi32(_mm256_max_epi32(_mm256_cvttps_epi32(s), _mm256_setzero_si256()),
                                _mm256_set1_epi32((int)(lv->res - 1)));
        frac[a] = _mm256_sub_ps(s, _mm256_cvtepi32_ps(c[a]));
    }
    const __m256i offset = _mm256_set1_epi32((int)lv->offset);
    if (lv->dense) {
        const __m256i sy = _mm256_set1_epi32((int)lv->stride_y), sz = _mm256_set1_epi32((int)lv->stride_z);
        __m256i base = _mm256_add_epi32(_mm256_add_epi32(offset, c[0]),
                                        _mm256_add_epi32(_mm256_mullo_epi32(c[1], sy), _mm256_mullo_epi32(c[2], sz)));
        for (int k = 0; k < 8; k++) {
            __m256i r = base;
            if (k & 1) r = _mm256_add_epi32(r, one);
            if (k & 2) r = _mm256_add_epi32(r, sy);
            if (k & 4) r = _mm256_add_epi32(r, sz);
            row[k] = r;
        }
    } else {
        const __m256i py = _mm256_set1_epi32((int)(uint32_t)PRIME_Y), pz = _mm256_set1_epi32((int)(uint32_t)PRIME_Z);
        const __m256i mask = _mm256_set1_epi32((int)lv->mask);
        __m256i hx[2] = {c[0], _mm256_add_epi32(c[0], one)};
        __m256i hy[2] = {_mm256_mullo_epi32(c[1], py), _mm256_mullo_epi32(_mm256_add_epi32(c[1], one), py)};
        __m256i hz[2] = {_mm256_mullo_epi32(c[2], pz), _mm256_mullo_epi32(_mm256_add_epi32(c[2], one), pz)};
        for (int k = 0; k < 8; k++) {
            __m256i h = _mm256_xor_si256(_mm256_xor_si256(hx[k & 1], hy[(k >> 1) & 1]), hz[k >> 2]);
            row[k] = _mm256_add_epi32(offset, _mm256_and_si256(h, mask));
        }
    }
}

/* bfloat16 bits of x in the low 16 bits of each lane, as bf16_bits16. */
AVX2_TARGET INLINE __m256i bf16_bits8(__m256 x) {
    __m256i b = _mm256_castps_si256(x);
    __m256i round = _mm256_add_epi32(_mm256_set1_epi32(0x7fff), _mm256_and_si256(_mm256_srli_epi32(b, 16), _mm256_set1_epi32(1)));
    __m256i r = _mm256_srli_epi32(_mm256_add_epi32(b, round), 16);
    __m256i nan = _mm256_cmpgt_epi32(_mm256_and_si256(b, _mm256_set1_epi32(0x7fffffff)), _mm256_set1_epi32(0x7f800000));
    return _mm256_blendv_epi8(r, _mm256_set1_epi32(0x7fc0), nan);
}

/* Features 0 and 1 (8 lanes each) of the table rows in row (rows of two floats, read as doubles). */
AVX2_TARGET INLINE void gather8(const float *table, __m256i row, __m256 *f0, __m256 *f1) {
    __m256 lo = _mm256_castpd_ps(_mm256_i32gather_pd((const double *)table, _mm256_castsi256_si128(row), 8));
    __m256 hi = _mm256_castpd_ps(_mm256_i32gather_pd((const double *)table, _mm256_extracti128_si256(row, 1), 8));
    /* lo = a0 b0 a1 b1 | a2 b2 a3 b3, hi = a4 b4 a5 b5 | a6 b6 a7 b7: even and odd floats of each
     * 128-bit half, then the 64-bit quarters back in order. */
    __m256 even = _mm256_shuffle_ps(lo, hi, _MM_SHUFFLE(2, 0, 2, 0)), odd = _mm256_shuffle_ps(lo, hi, _MM_SHUFFLE(3, 1, 3, 1));
    *f0 = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(even), _MM_SHUFFLE(3, 1, 2, 0)));
    *f1 = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(odd), _MM_SHUFFLE(3, 1, 2, 0)));
}

/* Requests the corner rows of points i .. i + 8 of this level. */
AVX2_TARGET INLINE void prefetch8(const float *planes, int64_t n, int64_t i, const level_t *lv, const float *table,
                                  int write) {
    __m256i row[8];
    __m256 unused[3];
    int32_t rows[8] __attribute__((aligned(32)));
    corners8(planes, n, i, lv, row, unused);
    for (int k = 0; k < 8; k++) {
        _mm256_store_si256((__m256i *)rows, row[k]);
        for (int q = 0; q < 8; q++) {
            if (write) __builtin_prefetch(table + (int64_t)rows[q] * 2, 1, 1);
            else __builtin_prefetch(table + (int64_t)rows[q] * 2, 0, 1);
        }
    }
}

/* Block b of 8 points (of blocks): its corner rows and their trilinear weights (as weights_f32), the
 * block SIMD_PREFETCH_AHEAD points ahead requested (for writing when write). */
AVX2_TARGET INLINE void block8(const float *planes, int64_t n, int64_t b, int64_t blocks, const level_t *lv,
                               const float *table, int write, __m256i row[8], __m256 w[8]) {
    const __m256 one = _mm256_set1_ps(1.0f);
    if (b + SIMD_PREFETCH_AHEAD / 8 < blocks) prefetch8(planes, n, 8 * b + SIMD_PREFETCH_AHEAD, lv, table, write);
    __m256 f[3];
    corners8(planes, n, 8 * b, lv, row, f);
    __m256 gx[2] = {_mm256_sub_ps(one, f[0]), f[0]}, gy[2] = {_mm256_sub_ps(one, f[1]), f[1]};
    __m256 gz[2] = {_mm256_sub_ps(one, f[2]), f[2]};
    for (int k = 0; k < 8; k++) w[k] = _mm256_mul_ps(_mm256_mul_ps(gx[k & 1], gy[(k >> 1) & 1]), gz[k >> 2]);
}

/* As forward_level_avx512, 8 points at a time: the points [0, n - n % 8). */
AVX2_TARGET static int64_t forward_level_avx2(const float *planes, const float *table, void *out, int64_t n, int64_t l,
                                              int64_t num_levels, const level_t *lv, int bf16_out) {
    int64_t blocks = n / 8;
    for (int64_t b = 0; b < blocks; b++) {
        __m256i row[8];
        __m256 w[8];
        block8(planes, n, b, blocks, lv, table, 0, row, w);
        __m256 acc0 = _mm256_setzero_ps(), acc1 = _mm256_setzero_ps();
        for (int k = 0; k < 8; k++) {
            __m256 t0, t1;
            gather8(table, row[k], &t0, &t1);
            acc0 = _mm256_add_ps(acc0, _mm256_mul_ps(w[k], t0));
            acc1 = _mm256_add_ps(acc1, _mm256_mul_ps(w[k], t1));
        }
        int64_t first = (8 * b * num_levels + l) * 2, stride = num_levels * 2;
        if (bf16_out) {
            uint32_t pair[8] __attribute__((aligned(32)));
            _mm256_store_si256((__m256i *)pair, _mm256_or_si256(bf16_bits8(acc0), _mm256_slli_epi32(bf16_bits8(acc1), 16)));
            for (int q = 0; q < 8; q++) memcpy((uint16_t *)out + first + q * stride, &pair[q], 4);
        } else {
            float pair[16] __attribute__((aligned(32)));
            __m256 lo = _mm256_unpacklo_ps(acc0, acc1), hi = _mm256_unpackhi_ps(acc0, acc1);  /* pairs 0 1 4 5, 2 3 6 7 */
            _mm256_store_ps(pair, _mm256_permute2f128_ps(lo, hi, 0x20));
            _mm256_store_ps(pair + 8, _mm256_permute2f128_ps(lo, hi, 0x31));
            for (int q = 0; q < 8; q++) memcpy((float *)out + first + q * stride, &pair[2 * q], 8);
        }
    }
    return 8 * blocks;
}

/* backward_level_f32 (bf16_grad 0) or backward_level_f32_bf16 (1) for the points [0, n - n % 8): corners
 * and weights 8 points at a time, then the scatter-add point by point, corner by corner, in the scalar
 * loop's order (so the same sums).  Serves the AVX-512 path too: 16-wide corners did not make it faster. */
AVX2_TARGET static int64_t backward_table_level_avx2(const float *planes, const void *grad_out, float *grad_table,
                                                     int64_t n, int64_t l, int64_t num_levels, const level_t *lv,
                                                     int bf16_grad) {
    int64_t blocks = n / 8;
    for (int64_t b = 0; b < blocks; b++) {
        __m256i row[8];
        __m256 weight[8];
        block8(planes, n, b, blocks, lv, grad_table, 1, row, weight);
        int32_t rows[8][8] __attribute__((aligned(32)));
        float w[8][8] __attribute__((aligned(32)));
        for (int k = 0; k < 8; k++) {
            _mm256_store_si256((__m256i *)rows[k], row[k]);
            _mm256_store_ps(w[k], weight[k]);
        }
        for (int q = 0; q < 8; q++) {
            int64_t first = ((8 * b + q) * num_levels + l) * 2;
            float g0, g1;
            if (bf16_grad) {
                g0 = bf16_to_f32(((const uint16_t *)grad_out)[first]);
                g1 = bf16_to_f32(((const uint16_t *)grad_out)[first + 1]);
            } else {
                g0 = ((const float *)grad_out)[first];
                g1 = ((const float *)grad_out)[first + 1];
            }
            for (int k = 0; k < 8; k++) {
                float *t = grad_table + (int64_t)rows[k][q] * 2;
                t[0] += w[k][q] * g0;
                t[1] += w[k][q] * g1;
            }
        }
    }
    return 8 * blocks;
}

/* As backward_points_level_avx512, 8 points at a time: the points [0, n - n % 8). */
AVX2_TARGET static int64_t backward_points_level_avx2(const float *planes, const float *table, const void *grad_out,
                                                      float *grad_points, int64_t n, int64_t l, int64_t num_levels,
                                                      const level_t *lv, int bf16_grad) {
    const __m256i out_row = _mm256_mullo_epi32(_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_epi32((int)num_levels));
    const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f), res = _mm256_set1_ps((float)lv->res);
    const __m256 sign[2] = {_mm256_set1_ps(-1.0f), one};
    int64_t blocks = n / 8;
    for (int64_t b = 0; b < blocks; b++) {
        if (b + SIMD_PREFETCH_AHEAD / 8 < blocks) prefetch8(planes, n, 8 * b + SIMD_PREFETCH_AHEAD, lv, table, 0);
        __m256i row[8];
        __m256 f[3], g0, g1;
        corners8(planes, n, 8 * b, lv, row, f);
        int64_t first = (8 * b * num_levels + l) * 2;
        if (bf16_grad) {
            __m256i bits = _mm256_i32gather_epi32((const int *)((const uint16_t *)grad_out + first), out_row, 4);
            g0 = _mm256_castsi256_ps(_mm256_slli_epi32(bits, 16));
            g1 = _mm256_castsi256_ps(_mm256_and_si256(bits, _mm256_set1_epi32((int)0xffff0000u)));
        } else {
            gather8((const float *)grad_out + first, out_row, &g0, &g1);
        }
        __m256 gx[2] = {_mm256_sub_ps(one, f[0]), f[0]}, gy[2] = {_mm256_sub_ps(one, f[1]), f[1]};
        __m256 gz[2] = {_mm256_sub_ps(one, f[2]), f[2]};
        __m256 d0 = zero, d1 = zero, d2 = zero;
        for (int k = 0; k < 8; k++) {
            int bx = k & 1, by = (k >> 1) & 1, bz = k >> 2;
            __m256 t0, t1;
            gather8(table, row[k], &t0, &t1);
            __m256 gv = _mm256_add_ps(_mm256_add_ps(zero, _mm256_mul_ps(g0, t0)), _mm256_mul_ps(g1, t1));
            d0 = _mm256_add_ps(d0, _mm256_mul_ps(_mm256_mul_ps(_mm256_mul_ps(sign[bx], gy[by]), gz[bz]), gv));
            d1 = _mm256_add_ps(d1, _mm256_mul_ps(_mm256_mul_ps(_mm256_mul_ps(gx[bx], sign[by]), gz[bz]), gv));
            d2 = _mm256_add_ps(d2, _mm256_mul_ps(_mm256_mul_ps(_mm256_mul_ps(gx[bx], gy[by]), sign[bz]), gv));
        }
        float d[3][8] __attribute__((aligned(32)));
        _mm256_store_ps(d[0], _mm256_mul_ps(d0, res));
        _mm256_store_ps(d[1], _mm256_mul_ps(d1, res));
        _mm256_store_ps(d[2], _mm256_mul_ps(d2, res));
        for (int q = 0; q < 8; q++)
            for (int a = 0; a < 3; a++) {
                float p = planes[a * n + 8 * b + q];
                if (p >= 0.0f && p <= 1.0f) grad_points[3 * (8 * b + q) + a] += d[a][q];
            }
    }
    return 8 * blocks;
}

/* The widest path this CPU runs. */
static int simd_supported(void) {
    if (__builtin_cpu_supports("avx512f")) return SIMD_AVX512;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return SIMD_AVX2;
    return SIMD_SCALAR;
}

static int64_t simd_forward(int path, const float *planes, const float *table, void *out, int64_t n, int64_t l,
                            int64_t num_levels, const level_t *lv, int bf16_out) {
    if (path == SIMD_AVX512) return forward_level_avx512(planes, table, out, n, l, num_levels, lv, bf16_out);
    return forward_level_avx2(planes, table, out, n, l, num_levels, lv, bf16_out);
}

static int64_t simd_backward_points(int path, const float *planes, const float *table, const void *grad_out,
                                    float *grad_points, int64_t n, int64_t l, int64_t num_levels, const level_t *lv,
                                    int bf16_grad) {
    if (path == SIMD_AVX512)
        return backward_points_level_avx512(planes, table, grad_out, grad_points, n, l, num_levels, lv, bf16_grad);
    return backward_points_level_avx2(planes, table, grad_out, grad_points, n, l, num_levels, lv, bf16_grad);
}

#define SIMD_FORWARD_F32(path, planes, table, out, n, l, num_levels, lv) \
    simd_forward(path, planes, table, out, n, l, num_levels, lv, 0)
#define SIMD_FORWARD_F32_BF16(path, planes, table, out, n, l, num_levels, lv) \
    simd_forward(path, planes, table, out, n, l, num_levels, lv, 1)
#define SIMD_BACKWARD_TABLE_F32(planes, grad_out, grad_table, n, l, num_levels, lv) \
    backward_table_level_avx2(planes, grad_out, grad_table, n, l, num_levels, lv, 0)
#define SIMD_BACKWARD_TABLE_F32_BF16(planes, grad_out, grad_table, n, l, num_levels, lv) \
    backward_table_level_avx2(planes, grad_out, grad_table, n, l, num_levels, lv, 1)
#define SIMD_BACKWARD_POINTS_F32(path, planes, table, grad_out, grad_points, n, l, num_levels, lv) \
    simd_backward_points(path, planes, table, grad_out, grad_points, n, l, num_levels, lv, 0)
#define SIMD_BACKWARD_POINTS_F32_BF16(path, planes, table, grad_out, grad_points, n, l, num_levels, lv) \
    simd_backward_points(path, planes, table, grad_out, grad_points, n, l, num_levels, lv, 1)
#else
static int simd_supported(void) { return SIMD_SCALAR; }
#define SIMD_FORWARD_F32(...) 0
#define SIMD_FORWARD_F32_BF16(...) 0
#define SIMD_BACKWARD_POINTS_F32(...) 0
#define SIMD_BACKWARD_TABLE_F32(...) 0
#define SIMD_BACKWARD_TABLE_F32_BF16(...) 0
#define SIMD_BACKWARD_POINTS_F32_BF16(...) 0
#endif
#define NO_SIMD(...) 0

/* The vector path serving this call (SIMD_SCALAR: none): the widest the CPU runs, capped at the one
 * asked for, for two features per level with every row and output index within its 32-bit lanes. */
static int simd_serves(int64_t F, int64_t rows, int64_t num_levels) {
    if (F != 2 || rows > INT32_MAX || 16 * num_levels > INT32_MAX) return SIMD_SCALAR;
    int supported = simd_supported();
    return simd_requested < supported ? simd_requested : supported;
}

/* Caps the vector path at request (SIMD_SCALAR, SIMD_AVX2 or SIMD_AVX512; -1 only asks); returns the
 * path that now serves F == 2 calls.  The tests compare every path, the benchmark times each. */
int hashgrid_simd(int request) {
    if (request >= 0) simd_requested = request;
    int supported = simd_supported();
    return simd_requested < supported ? simd_requested : supported;
}

HASHGRID_KERNELS(float, float, AS_IS, AS_IS, f32, SIMD_FORWARD_F32, SIMD_BACKWARD_TABLE_F32, SIMD_BACKWARD_POINTS_F32,
                 coordinate_planes)
HASHGRID_KERNELS(double, double, AS_IS, AS_IS, f64, NO_SIMD, NO_SIMD, NO_SIMD, NO_PLANES)
HASHGRID_KERNELS(float, uint16_t, bf16_to_f32, f32_to_bf16, f32_bf16, SIMD_FORWARD_F32_BF16, SIMD_BACKWARD_TABLE_F32_BF16,
                 SIMD_BACKWARD_POINTS_F32_BF16, coordinate_planes)
