/* Native batched rollouts for prhea's forward model (loaded with ctypes; see sim/native.py).
 *
 * For each of m sequences of k env steps: restore the full physics state and the solver warm
 * start, then per env step set the control, call mj_step frame_skip times, optionally
 * mj_rnePostConstraint (as Gymnasium does after every step), and copy the MjData fields the
 * task reads into one row of a record: [time, field 0, field 1, ...]. A sequence stops at its
 * first step whose record leaves one of the task's healthy ranges. Sequences are handed out
 * one at a time to the threads of a persistent pool, each with its own mjData.
 *
 * The library is loaded with ctypes; `import prhea._native` also works (_native_module.c), but
 * the module is empty. `prhea_abi_version` and the `prhea_*_size` functions let the loader
 * refuse a build whose structs differ from its ctypes mirrors.
 *
 * Closed loop (p-RHEA's generation 1): with a policy, the control of each step is computed
 * here from the record of the step before (the start row for the first): the observation is
 * read from record columns through a small program (copy, sin, cos or clip per element), a
 * leaky-ReLU MLP gives the Gaussian's mean, pre-drawn noise times the std is added, and the
 * action is clipped to the bounds and written to the control array.
 *
 * No MuJoCo header is needed: the MuJoCo functions come in as pointers, looked up by the
 * caller in the libmujoco that the `mujoco` Python package has loaded, and the mjModel and
 * mjData arguments are opaque pointers. mjtNum is double in the official builds.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "_native.h"

#define MJ_STATE_TIME 1

typedef void (*step_fn)(const void *m, void *d);
typedef void (*set_state_fn)(const void *m, void *d, const double *state, int sig);
typedef void (*get_state_fn)(const void *m, const void *d, double *state, int sig);

#define OBS_COPY 0
#define OBS_SIN 1
#define OBS_COS 2
#define OBS_CLIP 3

/* a_t = clip(mu(obs_t) + std * noise_t, low, high), mu = obs -> h1 -> h2 (leaky) -> action */
typedef struct {
  int32_t obs_dim, hidden1, hidden2, action_dim;
  const int32_t *obs_column, *obs_op; /* (obs_dim,) observation program */
  const double *obs_low, *obs_high;   /* (obs_dim,) bounds of OBS_CLIP */
  const double *w1, *b1, *w2, *b2, *w3, *b3; /* row-major (in, out) weights */
  const double *std, *low, *high;            /* (action_dim,) */
  double leak;
  const double *noise;     /* (m, k, action_dim) standard normal draws */
  const double *record_in; /* (m, width) the start state's record row */
  double *scratch;         /* (nthread, obs_dim + hidden1 + hidden2) */
} prhea_policy;

typedef struct {
  /* MuJoCo */
  step_fn step;
  set_state_fn set_state;
  get_state_fn get_state;
  step_fn rne_post; /* mj_rnePostConstraint, or NULL */
  const void *model;
  int32_t state_spec, nstate, nv, nu, frame_skip;
  /* batch */
  int32_t m, k, width;
  const double *physics_in; /* (m, nstate) */
  const double *warm_in;    /* (m, nv) */
  double *ctrl;             /* (m, k, nu): read, or written by the policy */
  double *physics_out;      /* (m, nstate) */
  double *warm_out;         /* (m, nv) */
  double *record;           /* (m, k, width) */
  int32_t *steps;           /* (m,) steps simulated */
  /* what to record */
  int32_t nfields;
  const int64_t *field_len; /* (nfields,) doubles per field */
  /* healthy ranges: stop after the first step where a column leaves its range */
  int32_t nranges;
  const int32_t *range_col;
  const double *range_lo, *range_hi;
  const int32_t *range_closed;
  /* per thread: mjData*, and the addresses of its ctrl, qacc_warmstart and fields */
  int32_t nthread; /* unused by the pool, which has its own count */
  void *const *datas;         /* (nthread,) */
  double *const *ctrl_ptr;    /* (nthread,) */
  double *const *warm_ptr;    /* (nthread,) */
  double *const *field_ptr;   /* (nthread, nfields) */
  int32_t next;               /* next sequence to hand out */
  const prhea_policy *policy; /* NULL: open loop */
} prhea_job;

static int healthy(const prhea_job *j, const double *row) {
  for (int32_t r = 0; r < j->nranges; r++) {
    double v = row[j->range_col[r]];
    int ok = j->range_closed[r] ? (v >= j->range_lo[r] && v <= j->range_hi[r])
                                : (v > j->range_lo[r] && v < j->range_hi[r]);
    if (!ok) return 0;
  }
  return 1;
}

/* out (n) = in (k) w (k, n) + b, then the leaky ReLU if `hidden` */
KERNEL static void layer(const double *restrict in, const double *restrict w,
                         const double *restrict b, double *restrict out, int32_t k_dim,
                         int32_t n_dim, int hidden, double leak) {
  memcpy(out, b, sizeof(double) * n_dim);
  for (int32_t k = 0; k < k_dim; k++) {
    double a = in[k];
    const double *wk = w + (size_t)k * n_dim;
    for (int32_t n = 0; n < n_dim; n++) out[n] += a * wk[n];
  }
  if (hidden)
    for (int32_t n = 0; n < n_dim; n++) out[n] = out[n] > 0 ? out[n] : leak * out[n];
}

/* The policy's action for the state recorded in `row`, with this step's noise. */
static void policy_action(const prhea_policy *p, const double *row, const double *noise,
                          double *scratch, double *action) {
  double *obs = scratch, *h1 = obs + p->obs_dim, *h2 = h1 + p->hidden1;
  for (int32_t o = 0; o < p->obs_dim; o++) {
    double v = row[p->obs_column[o]];
    switch (p->obs_op[o]) {
      case OBS_SIN: v = sin(v); break;
      case OBS_COS: v = cos(v); break;
      case OBS_CLIP:
        v = v < p->obs_low[o] ? p->obs_low[o] : (v > p->obs_high[o] ? p->obs_high[o] : v);
        break;
      default: break;
    }
    obs[o] = v;
  }
  layer(obs, p->w1, p->b1, h1, p->obs_dim, p->hidden1, 1, p->leak);
  layer(h1, p->w2, p->b2, h2, p->hidden1, p->hidden2, 1, p->leak);
  layer(h2, p->w3, p->b3, action, p->hidden2, p->action_dim, 0, 0.0);
  for (int32_t a = 0; a < p->action_dim; a++) {
    double v = action[a] + p->std[a] * noise[a];
    action[a] = v < p->low[a] ? p->low[a] : (v > p->high[a] ? p->high[a] : v);
  }
}

/* One worker's share of a job: sequences handed out one at a time. */
static void run_worker(void *arg, int32_t worker) {
  prhea_job *j = (prhea_job *)arg;
  void *d = j->datas[worker];
  double *ctrl = j->ctrl_ptr[worker];
  double *warm = j->warm_ptr[worker];
  double *const *fields = j->field_ptr + (size_t)worker * j->nfields;
  const prhea_policy *p = j->policy;
  double *scratch =
      p ? p->scratch + (size_t)worker * (p->obs_dim + p->hidden1 + p->hidden2) : NULL;
  for (;;) {
    int32_t i = __atomic_fetch_add(&j->next, 1, __ATOMIC_RELAXED);
    if (i >= j->m) break;
    j->set_state(j->model, d, j->physics_in + (size_t)i * j->nstate, j->state_spec);
    memcpy(warm, j->warm_in + (size_t)i * j->nv, sizeof(double) * j->nv);
    int32_t t = 0;
    while (t < j->k) {
      double *step_ctrl = j->ctrl + ((size_t)i * j->k + t) * j->nu;
      if (p) {
        const double *prev = t == 0 ? p->record_in + (size_t)i * j->width
                                    : j->record + ((size_t)i * j->k + t - 1) * j->width;
        policy_action(p, prev, p->noise + ((size_t)i * j->k + t) * p->action_dim, scratch,
                      step_ctrl);
      }
      memcpy(ctrl, step_ctrl, sizeof(double) * j->nu);
      for (int32_t s = 0; s < j->frame_skip; s++) j->step(j->model, d);
      if (j->rne_post) j->rne_post(j->model, d);
      double *row = j->record + ((size_t)i * j->k + t) * j->width;
      j->get_state(j->model, d, row, MJ_STATE_TIME);
      size_t offset = 1;
      for (int32_t f = 0; f < j->nfields; f++) {
        memcpy(row + offset, fields[f], sizeof(double) * j->field_len[f]);
        offset += j->field_len[f];
      }
      t++;
      if (!healthy(j, row)) break;
    }
    j->steps[i] = t;
    j->get_state(j->model, d, j->physics_out + (size_t)i * j->nstate, j->state_spec);
    memcpy(j->warm_out + (size_t)i * j->nv, warm, sizeof(double) * j->nv);
  }
}

/* A persistent pool: nthread - 1 workers plus the calling thread. Between jobs the workers
 * spin for a short while (the planner calls again within microseconds during closed-loop
 * rollouts), then sleep on a condition variable. */
#define SPIN_ITERATIONS 200000

typedef struct {
  prhea_pool *pool;
  int32_t index;
} prhea_worker;

struct prhea_pool {
  int32_t nthread;
  pthread_t threads[MAX_THREADS];
  prhea_worker workers[MAX_THREADS];
  pthread_mutex_t mutex;
  pthread_cond_t wake, done;
  prhea_task fn; /* the current job: fn(arg, worker) on every thread */
  void *arg;
  uint64_t epoch;
  int32_t busy;
  int32_t stop;
};

static void *pool_thread(void *arg) {
  prhea_worker *w = (prhea_worker *)arg;
  prhea_pool *p = w->pool;
  uint64_t seen = 0;
  for (;;) {
    uint64_t epoch = __atomic_load_n(&p->epoch, __ATOMIC_ACQUIRE);
    for (int spin = 0; epoch == seen && spin < SPIN_ITERATIONS; spin++) {
      if (__atomic_load_n(&p->stop, __ATOMIC_ACQUIRE)) return NULL;
      epoch = __atomic_load_n(&p->epoch, __ATOMIC_ACQUIRE);
    }
    if (epoch == seen) {
      pthread_mutex_lock(&p->mutex);
      while (__atomic_load_n(&p->epoch, __ATOMIC_ACQUIRE) == seen &&
             !__atomic_load_n(&p->stop, __ATOMIC_ACQUIRE))
        pthread_cond_wait(&p->wake, &p->mutex);
      epoch = __atomic_load_n(&p->epoch, __ATOMIC_ACQUIRE);
      pthread_mutex_unlock(&p->mutex);
    }
    if (__atomic_load_n(&p->stop, __ATOMIC_ACQUIRE)) return NULL;
    seen = epoch;
    prhea_task fn = __atomic_load_n(&p->fn, __ATOMIC_ACQUIRE);
    fn(__atomic_load_n(&p->arg, __ATOMIC_ACQUIRE), w->index);
    if (__atomic_sub_fetch(&p->busy, 1, __ATOMIC_ACQ_REL) == 0) {
      pthread_mutex_lock(&p->mutex);
      pthread_cond_signal(&p->done);
      pthread_mutex_unlock(&p->mutex);
    }
  }
}

/* A pool for jobs of nthread threads (fewer if some cannot be started); NULL if out of
 * memory. */
prhea_pool *prhea_pool_create(int32_t nthread) {
  prhea_pool *p = (prhea_pool *)calloc(1, sizeof(prhea_pool));
  if (!p) return NULL;
  p->nthread = nthread < 1 ? 1 : (nthread > MAX_THREADS ? MAX_THREADS : nthread);
  pthread_mutex_init(&p->mutex, NULL);
  pthread_cond_init(&p->wake, NULL);
  pthread_cond_init(&p->done, NULL);
  for (int32_t w = 1; w < p->nthread; w++) {
    p->workers[w].pool = p;
    p->workers[w].index = w;
    if (pthread_create(&p->threads[w], NULL, pool_thread, &p->workers[w]) != 0) {
      p->nthread = w; /* run with the workers that did start */
      break;
    }
  }
  return p;
}

void prhea_pool_destroy(prhea_pool *p) {
  if (!p) return;
  pthread_mutex_lock(&p->mutex);
  __atomic_store_n(&p->stop, 1, __ATOMIC_RELEASE);
  pthread_cond_broadcast(&p->wake);
  pthread_mutex_unlock(&p->mutex);
  for (int32_t w = 1; w < p->nthread; w++) pthread_join(p->threads[w], NULL);
  pthread_mutex_destroy(&p->mutex);
  pthread_cond_destroy(&p->wake);
  pthread_cond_destroy(&p->done);
  free(p);
}

int32_t prhea_pool_size(const prhea_pool *p) { return p->nthread; }

/* Run fn(arg, worker) on each of the pool's threads, worker 0 being the calling one, and
 * return when all have returned. Not reentrant: one job at a time per pool. */
void prhea_pool_execute(prhea_pool *p, prhea_task fn, void *arg) {
  int32_t helpers = p->nthread - 1;
  __atomic_store_n(&p->fn, fn, __ATOMIC_RELEASE);
  __atomic_store_n(&p->arg, arg, __ATOMIC_RELEASE);
  __atomic_store_n(&p->busy, helpers, __ATOMIC_RELEASE);
  if (helpers > 0) {
    __atomic_add_fetch(&p->epoch, 1, __ATOMIC_ACQ_REL);
    pthread_mutex_lock(&p->mutex);
    pthread_cond_broadcast(&p->wake);
    pthread_mutex_unlock(&p->mutex);
  }
  fn(arg, 0);
  for (int spin = 0; __atomic_load_n(&p->busy, __ATOMIC_ACQUIRE) > 0 && spin < SPIN_ITERATIONS;
       spin++) {
  }
  if (__atomic_load_n(&p->busy, __ATOMIC_ACQUIRE) > 0) {
    pthread_mutex_lock(&p->mutex);
    while (__atomic_load_n(&p->busy, __ATOMIC_ACQUIRE) > 0) pthread_cond_wait(&p->done, &p->mutex);
    pthread_mutex_unlock(&p->mutex);
  }
}

int32_t prhea_abi_version(void) { return PRHEA_ABI_VERSION; }

/* The struct sizes, which the loader compares with its ctypes mirrors. */
int64_t prhea_job_size(void) { return (int64_t)sizeof(prhea_job); }
int64_t prhea_policy_size(void) { return (int64_t)sizeof(prhea_policy); }

/* Run a rollout job on the pool's threads; returns the thread count. */
int32_t prhea_pool_run(prhea_pool *p, prhea_job *j) {
  j->next = 0;
  prhea_pool_execute(p, run_worker, j);
  return p->nthread;
}
