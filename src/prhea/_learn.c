/* Native learning step of p-RHEA (loaded with ctypes; see prhea/learner.py).
 *
 * NT minibatch updates of the policy and value networks (Section IV-A, Table III), the same
 * computation as `nets.train_steps` in JAX, in float32:
 *   loss = mean_i [ -log N(a*_i | mu(s_i), exp(log_std)^2) + 0.5 (R*_i - V(s_i))^2 ],
 *   the gradient clipped to global norm `max_norm` over both networks,
 *   RMSProp: nu = decay nu + (1 - decay) g^2, p -= lr g / sqrt(nu + eps).
 * Each network is obs -> H -> H (leaky ReLU) -> out, stored as one flat array:
 *   w1 (in, H), b1 (H), w2 (H, H), b2 (H), w3 (H, out), b3 (out), then log_std (out) for the
 *   policy; its RMSProp mean squares and its gradient have the same layout.
 * The two networks share no parameters, so with two threads each one's gradient is computed
 * by its own thread; the threads meet once per update to add up the global norm. With one
 * thread the same operations run in the same order, so the result does not depend on the
 * thread count.
 */
#include <math.h>
#include <sched.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "_native.h"

#define POLICY 0
#define VALUE 1
#define HALF_LOG_2PI 0.91893853320467274178f
#define SPINS_BEFORE_YIELD 4096

typedef struct {
  int32_t updates, batch, obs_dim, action_dim, hidden;
  float leak, learning_rate, decay, one_minus_decay, eps, max_norm;
  const float *obs;     /* (updates, batch, obs_dim) */
  const float *actions; /* (updates, batch, action_dim) */
  const float *returns; /* (updates, batch) */
  float *params[2];     /* flat, per network (layout above), updated in place */
  float *nu[2];         /* RMSProp mean squares, same layout, updated in place */
  float *grad[2];       /* scratch: the gradient, same layout */
  float *scratch[2];    /* scratch: 5 (batch, hidden), 2 (batch, out), hidden x max(hidden, out) */
  float *losses;        /* (updates, 2): policy loss, value loss of each update */
  double square_sum[2][2]; /* [update parity][network] sum of squared gradient entries */
  int32_t nthread;         /* set by prhea_learn: 1 or 2 */
  int32_t arrived, phase;  /* the two threads' barrier */
} prhea_learn_job;

static int32_t outputs(const prhea_learn_job *j, int net) {
  return net == POLICY ? j->action_dim : 1;
}

/* The matrix products are blocked into 2 x 32 tiles of the result held in registers, with
 * GCC/Clang vector types (and KERNEL's AVX2 + FMA clones, see _native.h). */
typedef float v8 __attribute__((vector_size(32)));
#define TILE_ROWS 2
#define TILE_VECTORS 4
#define TILE_COLS (8 * TILE_VECTORS)

static inline v8 load8(const float *p) {
  v8 v;
  memcpy(&v, p, sizeof v);
  return v;
}

static inline void store8(float *p, v8 v) { memcpy(p, &v, sizeof v); }

#ifdef PRHEA_WIDE_TILES
#include <immintrin.h>

/* gemm's tiles with AVX-512, where the CPU has it (measured on this project's Xeon: the 50
 * updates of a cycle take about half the time). Each element of the result goes through the
 * same operations in the same order as in gemm's 8-float tiles (the bias or 0, then one fused
 * multiply-add per inner index s), so the result is the same to the bit; only more of them
 * run at once: 16 floats per vector, 4 x 32 tiles, then 2 x 32 for the last rows. */
typedef float v16 __attribute__((vector_size(64)));
#define WIDE __attribute__((target("arch=x86-64-v4")))

static int wide_tiles;

/* PRHEA_NO_AVX512 (set, and not "" or "0") keeps the 8-float tiles, for the test that
 * compares the two (tests/test_learner.py) */
__attribute__((constructor)) static void detect_wide_tiles(void) {
  const char *off = getenv("PRHEA_NO_AVX512");
  if (off && *off && strcmp(off, "0") != 0) return;
  __builtin_cpu_init();
  wide_tiles = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
               __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq");
}

WIDE static inline __attribute__((always_inline)) void wide_tile(
    const float *a, int32_t row_stride, int32_t inner_stride, const float *b, const float *bias,
    float *c, int32_t r0, int32_t c0, int32_t inner, int32_t n, const int tile_rows) {
  v16 acc[4][2];
  for (int r = 0; r < tile_rows; r++)
    for (int v = 0; v < 2; v++) {
      if (bias)
        memcpy(&acc[r][v], bias + c0 + 16 * v, sizeof(v16));
      else
        acc[r][v] = (v16){0};
    }
  for (int32_t s = 0; s < inner; s++) {
    const float *bs = b + (size_t)s * n + c0;
    v16 bv[2];
    memcpy(&bv[0], bs, sizeof(v16));
    memcpy(&bv[1], bs + 16, sizeof(v16));
    for (int r = 0; r < tile_rows; r++) {
      float x = a[(size_t)(r0 + r) * row_stride + (size_t)s * inner_stride];
      for (int v = 0; v < 2; v++) acc[r][v] += x * bv[v];
    }
  }
  for (int r = 0; r < tile_rows; r++)
    for (int v = 0; v < 2; v++) memcpy(c + (size_t)(r0 + r) * n + c0 + 16 * v, &acc[r][v], 64);
}

/* out's 8 x 8 block = the transpose of in's, with AVX shuffles (rows `in_stride` and
 * `out_stride` floats apart) */
WIDE static void transpose_block(const float *in, int32_t in_stride, float *out,
                                 int32_t out_stride) {
  __m256 r[8], t[8];
  for (int i = 0; i < 8; i++) r[i] = _mm256_loadu_ps(in + (size_t)i * in_stride);
  for (int i = 0; i < 8; i += 2) {
    t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 8; i += 4) {
    r[i] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(3, 2, 3, 2));
    r[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(1, 0, 1, 0));
    r[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int i = 0; i < 4; i++) {
    _mm256_storeu_ps(out + (size_t)i * out_stride, _mm256_permute2f128_ps(r[i], r[i + 4], 0x20));
    _mm256_storeu_ps(out + (size_t)(i + 4) * out_stride,
                     _mm256_permute2f128_ps(r[i], r[i + 4], 0x31));
  }
}

/* The tiles of gemm (the largest multiples of 32 columns and 2 rows) */
WIDE static void wide_tiles_of(const float *a, int32_t row_stride, int32_t inner_stride,
                               const float *b, const float *bias, float *c, int32_t rows,
                               int32_t inner, int32_t n) {
  for (int32_t c0 = 0; c0 + TILE_COLS <= n; c0 += TILE_COLS) {
    int32_t r0 = 0;
    for (; r0 + 4 <= rows; r0 += 4)
      wide_tile(a, row_stride, inner_stride, b, bias, c, r0, c0, inner, n, 4);
    for (; r0 + TILE_ROWS <= rows; r0 += TILE_ROWS)
      wide_tile(a, row_stride, inner_stride, b, bias, c, r0, c0, inner, n, TILE_ROWS);
  }
}
#endif

/* c (rows, n) = a (rows, inner) b (inner, n) [+ bias (n) on every row], where a's element
 * (r, s) is a[r * row_stride + s * inner_stride] and b is row-major. */
KERNEL static void gemm(const float *a, int32_t row_stride, int32_t inner_stride, const float *b,
                        const float *bias, float *c, int32_t rows, int32_t inner, int32_t n) {
  /* column tiles outside: one tile's columns of b (inner x 32 floats) stay in L1 */
  int32_t c0 = 0, r0 = 0;
#ifdef PRHEA_WIDE_TILES
  if (wide_tiles) {
    wide_tiles_of(a, row_stride, inner_stride, b, bias, c, rows, inner, n);
    c0 = n / TILE_COLS * TILE_COLS;
    r0 = rows / TILE_ROWS * TILE_ROWS;
  } else
#endif
  for (; c0 + TILE_COLS <= n; c0 += TILE_COLS) {
    for (r0 = 0; r0 + TILE_ROWS <= rows; r0 += TILE_ROWS) {
      v8 acc[TILE_ROWS][TILE_VECTORS];
      for (int r = 0; r < TILE_ROWS; r++)
        for (int v = 0; v < TILE_VECTORS; v++)
          acc[r][v] = bias ? load8(bias + c0 + 8 * v) : (v8){0};
      for (int32_t s = 0; s < inner; s++) {
        const float *bs = b + (size_t)s * n + c0;
        v8 bv[TILE_VECTORS];
        for (int v = 0; v < TILE_VECTORS; v++) bv[v] = load8(bs + 8 * v);
        for (int r = 0; r < TILE_ROWS; r++) {
          float x = a[(size_t)(r0 + r) * row_stride + (size_t)s * inner_stride];
          for (int v = 0; v < TILE_VECTORS; v++) acc[r][v] += x * bv[v];
        }
      }
      for (int r = 0; r < TILE_ROWS; r++)
        for (int v = 0; v < TILE_VECTORS; v++)
          store8(c + (size_t)(r0 + r) * n + c0 + 8 * v, acc[r][v]);
    }
  }
  /* what the tiles did not cover: the last columns of every row, the last row */
  int32_t tiled_rows = c0 > 0 ? r0 : 0;
  for (int32_t r = 0; r < rows; r++) {
    int32_t from = r < tiled_rows ? c0 : 0;
    for (int32_t col = from; col < n; col++) {
      float sum = bias ? bias[col] : 0.0f;
      for (int32_t s = 0; s < inner; s++)
        sum += a[(size_t)r * row_stride + (size_t)s * inner_stride] * b[(size_t)s * n + col];
      c[(size_t)r * n + col] = sum;
    }
  }
}

/* y (B, N) = x (B, K) w (K, N) + b (N) */
static void dense(const float *x, const float *w, const float *b, float *y, int32_t rows,
                  int32_t k_dim, int32_t n_dim) {
  gemm(x, k_dim, 1, w, b, y, rows, k_dim, n_dim);
}

/* dw (K, N) = x^T (K, B) dy (B, N); db (N) = the sum of dy's rows */
static void dense_grad(const float *x, const float *dy, float *dw, float *db, int32_t rows,
                       int32_t k_dim, int32_t n_dim) {
  gemm(x, 1, k_dim, dy, NULL, dw, k_dim, rows, n_dim);
  memset(db, 0, sizeof(float) * n_dim);
  for (int32_t i = 0; i < rows; i++)
    for (int32_t n = 0; n < n_dim; n++) db[n] += dy[(size_t)i * n_dim + n];
}

/* wt (N, K) = w^T for w (K, N), in 8 x 8 blocks; whole blocks have fixed bounds, which the
 * compiler turns into vector shuffles (the transposes were a seventh of the learner's time) */
KERNEL static void transpose(const float *restrict w, float *restrict wt, int32_t k_dim,
                             int32_t n_dim) {
  for (int32_t k0 = 0; k0 < k_dim; k0 += 8)
    for (int32_t n0 = 0; n0 < n_dim; n0 += 8) {
      if (k0 + 8 <= k_dim && n0 + 8 <= n_dim) {
#ifdef PRHEA_WIDE_TILES
        if (wide_tiles) {
          transpose_block(w + (size_t)k0 * n_dim + n0, n_dim, wt + (size_t)n0 * k_dim + k0, k_dim);
          continue;
        }
#endif
        float block[8][8];
        for (int k = 0; k < 8; k++)
          for (int n = 0; n < 8; n++) block[n][k] = w[(size_t)(k0 + k) * n_dim + n0 + n];
        for (int n = 0; n < 8; n++)
          memcpy(wt + (size_t)(n0 + n) * k_dim + k0, block[n], sizeof block[n]);
        continue;
      }
      for (int32_t k = k0; k < k0 + 8 && k < k_dim; k++)
        for (int32_t n = n0; n < n0 + 8 && n < n_dim; n++)
          wt[(size_t)n * k_dim + k] = w[(size_t)k * n_dim + n];
    }
}

/* dx (B, K) = dy (B, N) w^T for w (K, N), through wt = w^T (scratch of N x K floats) */
static void dense_back(const float *dy, const float *w, float *wt, float *dx, int32_t rows,
                       int32_t k_dim, int32_t n_dim) {
  transpose(w, wt, k_dim, n_dim);
  gemm(dy, n_dim, 1, wt, NULL, dx, rows, n_dim, k_dim);
}

/* The sum of the squares of x's entries, in 8 float lanes added up in double. */
KERNEL static double square_sum(const float *x, int32_t size) {
  v8 acc = (v8){0};
  int32_t i = 0;
  for (; i + 8 <= size; i += 8) {
    v8 v = load8(x + i);
    acc += v * v;
  }
  double sum = 0;
  for (int lane = 0; lane < 8; lane++) sum += acc[lane];
  for (; i < size; i++) sum += (double)x[i] * x[i];
  return sum;
}

/* a = leaky_relu(z) */
static inline void leaky(const float *restrict z, float *restrict a, int32_t size, float leak) {
  for (int32_t i = 0; i < size; i++) a[i] = z[i] > 0 ? z[i] : leak * z[i];
}

/* d *= leaky_relu'(z), the derivative JAX takes of where(z > 0, z, leak z) */
static inline void leaky_back(const float *restrict z, float *restrict d, int32_t size,
                              float leak) {
  for (int32_t i = 0; i < size; i++) d[i] *= z[i] > 0 ? 1.0f : leak;
}

/* The gradient of one network's loss term for update u into j->grad[net]; its loss into
 * j->losses; returns the sum of the squared gradient entries. */
KERNEL static double network_gradient(prhea_learn_job *j, int net, int32_t u) {
  const int32_t rows = j->batch, in = j->obs_dim, h = j->hidden, out = outputs(j, net);
  const float leak = j->leak, inv_rows = 1.0f / (float)rows;
  const float *x = j->obs + (size_t)u * rows * in;
  const float *p = j->params[net];
  const float *w1 = p, *b1 = w1 + in * h, *w2 = b1 + h, *b2 = w2 + h * h, *w3 = b2 + h;
  const float *b3 = w3 + h * out, *log_std = b3 + out;
  float *g = j->grad[net];
  float *gw1 = g, *gb1 = gw1 + in * h, *gw2 = gb1 + h, *gb2 = gw2 + h * h, *gw3 = gb2 + h;
  float *gb3 = gw3 + h * out, *g_log_std = gb3 + out;
  float *z1 = j->scratch[net], *a1 = z1 + rows * h, *z2 = a1 + rows * h, *a2 = z2 + rows * h;
  float *da = a2 + rows * h, *y = da + rows * h, *dy = y + rows * out, *wt = dy + rows * out;

  dense(x, w1, b1, z1, rows, in, h);
  leaky(z1, a1, rows * h, leak);
  dense(a1, w2, b2, z2, rows, h, h);
  leaky(z2, a2, rows * h, leak);
  dense(a2, w3, b3, y, rows, h, out);

  float loss = 0;
  if (net == POLICY) {
    const float *actions = j->actions + (size_t)u * rows * out;
    for (int32_t k = 0; k < out; k++) g_log_std[k] = 0;
    for (int32_t i = 0; i < rows; i++) {
      for (int32_t k = 0; k < out; k++) {
        float std = expf(log_std[k]);
        float z = (actions[i * out + k] - y[i * out + k]) / std;
        loss += 0.5f * z * z + log_std[k] + HALF_LOG_2PI;
        dy[i * out + k] = -z / std * inv_rows;
        g_log_std[k] += (1.0f - z * z) * inv_rows;
      }
    }
  } else {
    const float *returns = j->returns + (size_t)u * rows;
    for (int32_t i = 0; i < rows; i++) {
      float error = returns[i] - y[i];
      loss += 0.5f * error * error;
      dy[i] = -error * inv_rows;
    }
  }
  j->losses[2 * u + net] = loss * inv_rows;

  dense_grad(a2, dy, gw3, gb3, rows, h, out);
  dense_back(dy, w3, wt, da, rows, h, out);
  leaky_back(z2, da, rows * h, leak);
  dense_grad(a1, da, gw2, gb2, rows, h, h);
  dense_back(da, w2, wt, a2, rows, h, h); /* a2 is free now: it holds d a1 */
  leaky_back(z1, a2, rows * h, leak);
  dense_grad(x, a2, gw1, gb1, rows, in, h);

  int32_t size = in * h + h + h * h + h + h * out + out + (net == POLICY ? out : 0);
  return square_sum(g, size);
}

/* The RMSProp step on one network, with the clipping factor of the global norm. */
KERNEL static void apply(prhea_learn_job *j, int net, float clip) {
  const int32_t in = j->obs_dim, h = j->hidden, out = outputs(j, net);
  int32_t size = in * h + h + h * h + h + h * out + out + (net == POLICY ? out : 0);
  float *p = j->params[net], *nu = j->nu[net];
  const float *g = j->grad[net];
  /* 1 - decay comes rounded from double, as optax's (1 - decay) * g^2 has it */
  const float decay = j->decay, rest = j->one_minus_decay, lr = j->learning_rate, eps = j->eps;
  for (int32_t i = 0; i < size; i++) {
    float gi = g[i] * clip;
    nu[i] = rest * gi * gi + decay * nu[i];
    p[i] -= lr * (gi / sqrtf(nu[i] + eps));
  }
}

/* Both threads wait here until the other has arrived. */
static void barrier(prhea_learn_job *j, int32_t *phase) {
  int32_t next = !*phase;
  *phase = next;
  if (__atomic_add_fetch(&j->arrived, 1, __ATOMIC_ACQ_REL) == 2) {
    __atomic_store_n(&j->arrived, 0, __ATOMIC_RELAXED);
    __atomic_store_n(&j->phase, next, __ATOMIC_RELEASE);
    return;
  }
  for (int32_t spin = 0; __atomic_load_n(&j->phase, __ATOMIC_ACQUIRE) != next; spin++)
    if (spin >= SPINS_BEFORE_YIELD) sched_yield();
}

static float clip_factor(const prhea_learn_job *j, int32_t parity) {
  double norm = sqrt(j->square_sum[parity][POLICY] + j->square_sum[parity][VALUE]);
  return norm < j->max_norm ? 1.0f : (float)(j->max_norm / norm);
}

static void learn_worker(void *arg, int32_t worker) {
  prhea_learn_job *j = (prhea_learn_job *)arg;
  if (worker >= j->nthread) return;
  int32_t phase = 0;
  for (int32_t u = 0; u < j->updates; u++) {
    int32_t parity = u & 1; /* the other parity may still be read by the other thread */
    if (j->nthread == 1) {
      j->square_sum[parity][POLICY] = network_gradient(j, POLICY, u);
      j->square_sum[parity][VALUE] = network_gradient(j, VALUE, u);
      float clip = clip_factor(j, parity);
      apply(j, POLICY, clip);
      apply(j, VALUE, clip);
    } else {
      j->square_sum[parity][worker] = network_gradient(j, worker, u);
      barrier(j, &phase);
      apply(j, worker, clip_factor(j, parity));
    }
  }
}

/* The job's size, which the loader compares with its ctypes mirror (prhea/learner.py). */
int64_t prhea_learn_job_size(void) { return (int64_t)sizeof(prhea_learn_job); }

/* Run the job's updates on up to two of the pool's threads; returns the threads used. */
int32_t prhea_learn(prhea_pool *p, prhea_learn_job *j) {
  j->nthread = prhea_pool_size(p) >= 2 ? 2 : 1;
  j->arrived = 0;
  j->phase = 0;
  prhea_pool_execute(p, learn_worker, j);
  return j->nthread;
}
