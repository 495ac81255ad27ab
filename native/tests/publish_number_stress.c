/* A stress test of the owner-thread publish numbering (native/src/fp_publish_number.h),
 * for tests/system/test_native_numbering.py. No ROS: it is compiled with
 * native/src/publish_number.c alone.
 *
 *   publish_number_stress ROUNDS THREADS COUNT
 *
 * Each round numbers one fresh count from THREADS threads (the same threads every
 * round). Even rounds switch mid-stream: thread 0 numbers alone first (the owner) and
 * keeps numbering until the others are done; each other thread starts once the count
 * passed 100 and takes COUNT numbers, so the switch to shared lands while the owner
 * numbers. Odd rounds start every thread at once (the first publish's claim races).
 * After each round every number in 1..total must have been given exactly once.
 * Prints "ok ROUNDS overlapped=N" (rounds where the owner took a number after another
 * thread's first: the switch happened mid-stream) or "FAIL ..." and exits 1. */
#include <pthread.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fp_publish_number.h"

#define MAX_THREADS 8
#define OWNER_CAP (1L << 22)  /* the owner stops here if the others are never scheduled */

static struct fp_publish_number number;
static long threads, count, round_number;
static uint64_t * given[MAX_THREADS];
static long taken[MAX_THREADS];
static atomic_int others_done;
static pthread_barrier_t round_start, round_end;

static void * numbering(void * arg)
{
  long t = (long)arg;
  for (;;) {
    pthread_barrier_wait(&round_start);
    if (round_number < 0) {
      return NULL;
    }
    int mid_stream = round_number % 2 == 0;
    long n = 0;
    if (t == 0 && mid_stream) {
      while ((n < count || atomic_load(&others_done) < threads - 1) && n < OWNER_CAP) {
        given[0][n++] = fp_publish_number_next(&number);
      }
    } else {
      while (mid_stream && atomic_load_explicit(&number.count, memory_order_relaxed) < 100) {
        sched_yield();
      }
      for (; n < count; ++n) {
        given[t][n] = fp_publish_number_next(&number);
      }
      atomic_fetch_add(&others_done, 1);
    }
    taken[t] = n;
    pthread_barrier_wait(&round_end);
  }
}

/* Every number in 1..total given once; the first bad one described in why. */
static int check_round(unsigned char * seen, long * total, char * why, size_t size)
{
  *total = 0;
  for (long t = 0; t < threads; ++t) {
    *total += taken[t];
  }
  memset(seen, 0, (size_t)*total + 1);
  for (long t = 0; t < threads; ++t) {
    for (long i = 0; i < taken[t]; ++i) {
      uint64_t x = given[t][i];
      if (x < 1 || x > (uint64_t)*total || seen[x]++) {
        snprintf(why, size, "number %llu given twice or out of 1..%ld (thread %ld)",
          (unsigned long long)x, *total, t);
        return -1;
      }
    }
  }
  return 0;  /* total numbers, each once, within 1..total: none skipped */
}

int main(int argc, char ** argv)
{
  if (argc != 4) {
    fprintf(stderr, "usage: publish_number_stress ROUNDS THREADS COUNT\n");
    return 2;
  }
  long rounds = strtol(argv[1], NULL, 10);
  threads = strtol(argv[2], NULL, 10);
  count = strtol(argv[3], NULL, 10);
  if (rounds < 1 || threads < 2 || threads > MAX_THREADS || count < 200) {
    fprintf(stderr, "publish_number_stress: ROUNDS >= 1, THREADS in [2, %d], COUNT >= 200\n",
      MAX_THREADS);
    return 2;
  }
  for (long t = 0; t < threads; ++t) {
    given[t] = malloc(sizeof(uint64_t) * (size_t)(t == 0 ? OWNER_CAP : count));
  }
  unsigned char * seen = malloc((size_t)(OWNER_CAP + threads * count + 1));
  pthread_barrier_init(&round_start, NULL, (unsigned)threads + 1);
  pthread_barrier_init(&round_end, NULL, (unsigned)threads + 1);
  pthread_t workers[MAX_THREADS];
  for (long t = 0; t < threads; ++t) {
    pthread_create(&workers[t], NULL, numbering, (void *)t);
  }
  long overlapped = 0;
  int failed = 0;
  for (long r = 0; r < rounds && !failed; ++r) {
    fp_publish_number_init(&number);
    atomic_store(&others_done, 0);
    round_number = r;
    pthread_barrier_wait(&round_start);
    pthread_barrier_wait(&round_end);
    char why[160];
    long total;
    if (check_round(seen, &total, why, sizeof why) != 0 ||
      atomic_load(&number.count) != (uint64_t)total)
    {
      if (atomic_load(&number.count) != (uint64_t)total) {
        snprintf(why, sizeof why, "count %llu after %ld numbers given",
          (unsigned long long)atomic_load(&number.count), total);
      }
      printf("FAIL round %ld (%s): %s\n", r, r % 2 == 0 ? "mid-stream" : "from the start", why);
      failed = 1;
    } else if (r % 2 == 0 && taken[0] > 0 && taken[1] > 0 &&
      given[0][taken[0] - 1] > given[1][0])
    {
      ++overlapped;
    }
  }
  round_number = -1;
  pthread_barrier_wait(&round_start);
  for (long t = 0; t < threads; ++t) {
    pthread_join(workers[t], NULL);
    free(given[t]);
  }
  free(seen);
  if (!failed) {
    printf("ok %ld overlapped=%ld\n", rounds, overlapped);
  }
  return failed;
}
