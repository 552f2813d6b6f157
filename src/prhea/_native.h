/* The thread pool shared by prhea's native rollouts (_native.c) and learner (_learn.c). */
#ifndef PRHEA_NATIVE_H
#define PRHEA_NATIVE_H

#include <stdint.h>

#define MAX_THREADS 256

/* The version of the interface between this library and its ctypes mirrors (prhea/kernel.py,
 * sim/native.py, learner.py): raise it whenever a struct, a function's arguments or the
 * meaning of a field changes, so that a library built from older sources is refused. */
#define PRHEA_ABI_VERSION 2

int32_t prhea_abi_version(void);

/* Hot loops get an AVX2 + FMA clone beside the baseline one where GCC can build and pick one
 * at load time (x86-64 Linux with glibc, whose ifuncs do the picking). */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__GLIBC__)
#define KERNEL __attribute__((target_clones("arch=x86-64-v3", "default")))
/* and the learner's matrix products get AVX-512 tiles where the CPU has them (_learn.c) */
#define PRHEA_WIDE_TILES 1
#else
#define KERNEL
#endif

typedef struct prhea_pool prhea_pool;
typedef void (*prhea_task)(void *arg, int32_t worker);

prhea_pool *prhea_pool_create(int32_t nthread);
void prhea_pool_destroy(prhea_pool *p);
int32_t prhea_pool_size(const prhea_pool *p);
void prhea_pool_execute(prhea_pool *p, prhea_task fn, void *arg);

#endif
