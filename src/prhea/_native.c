/* Native batched rollouts for prhea's forward model (loaded with ctypes; see sim/native.py).
 *
 * For each of m sequences of k env steps: restore the full physics state and the solver warm
 * start, then per env step set the control, call mj_step frame_skip times, optionally
 * mj_rnePostConstraint (as Gymnasium does after every step), and copy the MjData fields the
 * task reads into one row of a record: [time, field 0, field 1, ...]. A sequence stops at its
 * first step whose record leaves one of the task's healthy ranges. Sequences are handed out
 * one at a time to nthread POSIX threads, each with its own mjData.
 *
 * No MuJoCo header is needed: the MuJoCo functions come in as pointers, looked up by the
 * caller in the libmujoco that the `mujoco` Python package has loaded, and the mjModel and
 * mjData arguments are opaque pointers. mjtNum is double in the official builds.
 */
#include <pthread.h>
#include <stdint.h>
#include <string.h>

#define MJ_STATE_TIME 1
#define MAX_THREADS 256

typedef void (*step_fn)(const void *m, void *d);
typedef void (*set_state_fn)(const void *m, void *d, const double *state, int sig);
typedef void (*get_state_fn)(const void *m, const void *d, double *state, int sig);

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
  const double *ctrl;       /* (m, k, nu) */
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
  int32_t nthread;
  void *const *datas;         /* (nthread,) */
  double *const *ctrl_ptr;    /* (nthread,) */
  double *const *warm_ptr;    /* (nthread,) */
  double *const *field_ptr;   /* (nthread, nfields) */
  int32_t next;               /* next sequence to hand out */
} prhea_job;

typedef struct {
  prhea_job *job;
  int32_t worker;
} prhea_worker;

static int healthy(const prhea_job *j, const double *row) {
  for (int32_t r = 0; r < j->nranges; r++) {
    double v = row[j->range_col[r]];
    int ok = j->range_closed[r] ? (v >= j->range_lo[r] && v <= j->range_hi[r])
                                : (v > j->range_lo[r] && v < j->range_hi[r]);
    if (!ok) return 0;
  }
  return 1;
}

static void *run_worker(void *arg) {
  prhea_worker *w = (prhea_worker *)arg;
  prhea_job *j = w->job;
  void *d = j->datas[w->worker];
  double *ctrl = j->ctrl_ptr[w->worker];
  double *warm = j->warm_ptr[w->worker];
  double *const *fields = j->field_ptr + (size_t)w->worker * j->nfields;
  for (;;) {
    int32_t i = __atomic_fetch_add(&j->next, 1, __ATOMIC_RELAXED);
    if (i >= j->m) break;
    j->set_state(j->model, d, j->physics_in + (size_t)i * j->nstate, j->state_spec);
    memcpy(warm, j->warm_in + (size_t)i * j->nv, sizeof(double) * j->nv);
    int32_t t = 0;
    while (t < j->k) {
      memcpy(ctrl, j->ctrl + ((size_t)i * j->k + t) * j->nu, sizeof(double) * j->nu);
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
  return NULL;
}

/* Run the job on j->nthread threads (the calling one included). Returns 0, or -1 if a
 * thread could not be started (the work is then finished by the threads that did start). */
int prhea_simulate(prhea_job *j) {
  pthread_t threads[MAX_THREADS];
  prhea_worker workers[MAX_THREADS];
  int32_t n = j->nthread < 1 ? 1 : (j->nthread > MAX_THREADS ? MAX_THREADS : j->nthread);
  int32_t started = 1, status = 0;
  j->next = 0;
  for (int32_t w = 0; w < n; w++) {
    workers[w].job = j;
    workers[w].worker = w;
  }
  for (int32_t w = 1; w < n; w++) {
    if (pthread_create(&threads[w], NULL, run_worker, &workers[w]) != 0) {
      status = -1;
      break;
    }
    started++;
  }
  run_worker(&workers[0]);
  for (int32_t w = 1; w < started; w++) pthread_join(threads[w], NULL);
  return status;
}
