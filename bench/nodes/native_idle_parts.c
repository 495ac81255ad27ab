/* What each part of the shim's idle publish costs on this machine, for bench_native.py.
 *
 *   native_idle_parts ROUNDS ITERATIONS
 *
 * No ROS: the primitives the idle path of fp_intercept_publish is made of, each timed in
 * a loop of ITERATIONS, ROUNDS times (the median is reported, less an empty loop's cost):
 * an uncontended pthread rwlock read lock and unlock, an atomic_fetch_add on one counter
 * (the publish's numbering), a relaxed atomic load (a flag), the pthread_once fast path
 * (the delegate check), a walk of a linked list to its first and its eighth entry (the
 * registry's old lookup), one probe of an open-addressing table keyed by a pointer
 * (its new one) and the owner-thread numbering of a count this thread owns
 * (native/src/fp_publish_number.h: the numbering since; compiled with
 * native/src/publish_number.c). Prints one JSON line {"part": ns per operation, ...}. */
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "fp_publish_number.h"

struct node {
  const void * handle;
  struct node * next;
};

static pthread_rwlock_t lock = PTHREAD_RWLOCK_INITIALIZER;
static pthread_once_t once = PTHREAD_ONCE_INIT;
static atomic_uint_fast64_t counter;
static atomic_int flag;
static struct node nodes[8];
static struct node * _Atomic head;
static _Atomic(const void *) table_keys[64];
static void * _Atomic table_entries[64];
static struct fp_publish_number owned;

static void nothing(void) {}

static double now_ns(void)
{
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

/* The loop body is kept by the compiler: each part feeds a volatile sink. */
static volatile uintptr_t sink;

static double time_part(int part, long iterations, const void * wanted)
{
  double start = now_ns();
  uintptr_t acc = 0;
  for (long i = 0; i < iterations; ++i) {
    switch (part) {
      case 0:  /* the empty loop */
        acc += (uintptr_t)i;
        break;
      case 1:
        pthread_rwlock_rdlock(&lock);
        acc += (uintptr_t)i;
        pthread_rwlock_unlock(&lock);
        break;
      case 2:
        acc += atomic_fetch_add(&counter, 1);
        break;
      case 3:
        acc += (uintptr_t)atomic_load_explicit(&flag, memory_order_relaxed);
        break;
      case 4:
        pthread_once(&once, nothing);
        acc += (uintptr_t)i;
        break;
      case 5: {  /* the list walk, to the entry for wanted */
        struct node * n = atomic_load_explicit(&head, memory_order_relaxed);
        while (n != NULL && n->handle != wanted) {
          n = n->next;
        }
        acc += (uintptr_t)n;
        break;
      }
      case 6: {  /* one probe of the pointer-keyed table */
        uintptr_t h = ((uintptr_t)wanted >> 4) * UINT64_C(0x9E3779B97F4A7C15);
        size_t slot = (size_t)(h >> 58);
        while (atomic_load_explicit(&table_keys[slot], memory_order_acquire) != wanted) {
          slot = (slot + 1) & 63;
        }
        acc += (uintptr_t)atomic_load_explicit(&table_entries[slot], memory_order_relaxed);
        break;
      }
      case 7: {  /* the owner's numbering (the count claimed by this thread in main) */
        uint64_t next = 0;
        acc += (uintptr_t)fp_publish_number_as_owner(&owned, &next) + (uintptr_t)next;
        break;
      }
      default:
        break;
    }
  }
  sink = acc;
  return (now_ns() - start) / (double)iterations;
}

static int by_value(const void * a, const void * b)
{
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

static double median_ns(int part, long rounds, long iterations, const void * wanted)
{
  double * samples = calloc((size_t)rounds, sizeof *samples);
  if (samples == NULL) {
    return -1.0;
  }
  for (long r = 0; r < rounds; ++r) {
    samples[r] = time_part(part, iterations, wanted);
  }
  qsort(samples, (size_t)rounds, sizeof *samples, by_value);
  double median = samples[rounds / 2];
  free(samples);
  return median;
}

int main(int argc, char ** argv)
{
  if (argc != 3) {
    fprintf(stderr, "usage: native_idle_parts ROUNDS ITERATIONS\n");
    return 2;
  }
  long rounds = strtol(argv[1], NULL, 10), iterations = strtol(argv[2], NULL, 10);
  if (rounds < 1 || iterations < 1) {
    fprintf(stderr, "native_idle_parts: ROUNDS and ITERATIONS must be positive\n");
    return 2;
  }
  /* The list as the registry builds it (the newest first); its last entry is the oldest. */
  for (int i = 0; i < 8; ++i) {
    nodes[i].handle = &nodes[i];
    nodes[i].next = i > 0 ? &nodes[i - 1] : NULL;
  }
  atomic_store(&head, &nodes[7]);
  for (int i = 0; i < 8; ++i) {
    uintptr_t h = ((uintptr_t)&nodes[i] >> 4) * UINT64_C(0x9E3779B97F4A7C15);
    size_t slot = (size_t)(h >> 58);
    while (atomic_load(&table_keys[slot]) != NULL) {
      slot = (slot + 1) & 63;
    }
    atomic_store(&table_entries[slot], &nodes[i]);
    atomic_store(&table_keys[slot], &nodes[i]);
  }
  fp_publish_number_init(&owned);
  (void)fp_publish_number_next(&owned);  /* claimed by this thread (shared without membarrier) */
  static const char * names[] = {"empty_loop", "rwlock_rd_lock_unlock", "atomic_fetch_add",
    "relaxed_load", "pthread_once_done", "list_walk_first", "list_walk_eighth",
    "table_probe", "owner_numbering"};
  double empty = median_ns(0, rounds, iterations, NULL);
  printf("{\"%s\": %.2f", names[0], empty);
  for (int part = 1; part <= 8; ++part) {
    int timed = part <= 5 ? part : part - 1;  /* the walk is timed twice */
    const void * wanted = part == 5 ? (const void *)&nodes[7] : (const void *)&nodes[0];
    double ns = median_ns(timed, rounds, iterations, wanted) - empty;
    printf(", \"%s\": %.2f", names[part], ns);
  }
  printf("}\n");
  return 0;
}
