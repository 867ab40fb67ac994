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
 * memory the level passes stride through. */
#include <stdint.h>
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

/* Generates the kernels for table type T with out/grad_out type G, read by LOAD and written by STORE. */
#define HASHGRID_KERNELS(T, G, LOAD, STORE, SUFFIX)                                                        \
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
        _Pragma("omp parallel for schedule(dynamic, 1) num_threads(num_threads)")                          \
        for (int64_t j = 0; j < num_levels; j++) {                                                         \
            int64_t l = num_levels - 1 - j;                                                                \
            level_t lv = make_level(resolution, offset, dense, l);                                         \
            if (F == 2) forward_level_##SUFFIX(points, table, out, n, l, num_levels, &lv, 2);              \
            else forward_level_##SUFFIX(points, table, out, n, l, num_levels, &lv, F);                     \
        }                                                                                                  \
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
        _Pragma("omp parallel for schedule(dynamic, 1) num_threads(num_threads)")                          \
        for (int64_t j = 0; j < num_levels; j++) {                                                         \
            int64_t l = num_levels - 1 - j;                                                                \
            level_t lv = make_level(resolution, offset, dense, l);                                         \
            memset(grad_table + offset[l] * F, 0, (size_t)((offset[l + 1] - offset[l]) * F) * sizeof(T));  \
            if (F == 2) backward_level_##SUFFIX(points, grad_out, grad_table, n, l, num_levels, &lv, 2);   \
            else backward_level_##SUFFIX(points, grad_out, grad_table, n, l, num_levels, &lv, F);          \
        }                                                                                                  \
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
        _Pragma("omp parallel num_threads(num_threads)")                                                   \
        {                                                                                                  \
            T *mine = grad_partial + (int64_t)omp_get_thread_num() * n * 3;                                \
            _Pragma("omp for schedule(dynamic, 1)")                                                        \
            for (int64_t j = 0; j < num_levels; j++) {                                                     \
                int64_t l = num_levels - 1 - j;                                                            \
                level_t lv = make_level(resolution, offset, dense, l);                                     \
                if (F == 2)                                                                                \
                    backward_points_level_##SUFFIX(points, table, grad_out, mine, n, l, num_levels, &lv,   \
                                                   2);                                                     \
                else                                                                                       \
                    backward_points_level_##SUFFIX(points, table, grad_out, mine, n, l, num_levels, &lv,   \
                                                   F);                                                     \
            }                                                                                              \
        }                                                                                                  \
    }

HASHGRID_KERNELS(float, float, AS_IS, AS_IS, f32)
HASHGRID_KERNELS(double, double, AS_IS, AS_IS, f64)
HASHGRID_KERNELS(float, uint16_t, bf16_to_f32, f32_to_bf16, f32_bf16)
