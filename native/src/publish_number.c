/* Owner-thread publish numbering (see fp_publish_number.h). */
#include <linux/membarrier.h>
#include <pthread.h>
#include <sched.h>
#include <sys/syscall.h>
#include <unistd.h>

#include "fp_publish_number.h"

static pthread_once_t registered_once = PTHREAD_ONCE_INIT;
static int owner_mode;  /* membarrier registered: counts may be owned (set once) */
/* Held by a switch for its whole length, so a thread that finds a count switching
 * waits for it here; switches are rare (once per publisher at most). */
static pthread_mutex_t switching = PTHREAD_MUTEX_INITIALIZER;

static long membarrier(int command)
{
  return syscall(SYS_membarrier, command, 0, 0);
}

static void register_membarrier(void)
{
  long commands = membarrier(MEMBARRIER_CMD_QUERY);
  owner_mode = commands >= 0 && (commands & MEMBARRIER_CMD_PRIVATE_EXPEDITED) != 0 &&
    membarrier(MEMBARRIER_CMD_REGISTER_PRIVATE_EXPEDITED) == 0;
}

void fp_publish_number_init(struct fp_publish_number * number)
{
  pthread_once(&registered_once, register_membarrier);
  atomic_init(&number->count, 0);
  atomic_init(&number->owner, NULL);
  atomic_init(&number->owner_numbering, 0);
  atomic_init(&number->mode, owner_mode ? FP_NUMBER_OWNED : FP_NUMBER_SHARED);
}

/* Under `switching`: no owner numbers on number past this (its last count seen). */
static void switch_to_shared(struct fp_publish_number * number)
{
  atomic_store(&number->mode, FP_NUMBER_SWITCHING);
  /* Every running thread of the process passes a full fence before this returns (it
   * does not fail once registered: membarrier(2)); after it, the owner either shows its
   * mark below or sees the switch at its next look. */
  (void)membarrier(MEMBARRIER_CMD_PRIVATE_EXPEDITED);
  while (atomic_load_explicit(&number->owner_numbering, memory_order_acquire) != 0) {
    sched_yield();  /* the owner is inside its few instructions (or preempted there) */
  }
  atomic_store_explicit(&number->mode, FP_NUMBER_SHARED, memory_order_release);
}

uint64_t fp_publish_number_slow(struct fp_publish_number * number)
{
  if (atomic_load_explicit(&number->mode, memory_order_acquire) != FP_NUMBER_SHARED) {
    void * unowned = NULL;
    if (atomic_load_explicit(&number->owner, memory_order_relaxed) == NULL &&
      atomic_compare_exchange_strong(&number->owner, &unowned, __builtin_thread_pointer()))
    {
      return fp_publish_number_next(number);  /* this thread's now (or being switched) */
    }
    pthread_mutex_lock(&switching);
    if (atomic_load_explicit(&number->mode, memory_order_acquire) == FP_NUMBER_OWNED) {
      switch_to_shared(number);
    }
    pthread_mutex_unlock(&switching);
  }
  return atomic_fetch_add_explicit(&number->count, 1, memory_order_relaxed) + 1;
}
