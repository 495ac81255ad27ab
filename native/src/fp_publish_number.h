/* A publisher's publish numbers (publishers.c): each number given once, in the order
 * the publishes took them, multi-threaded publishers included (the seeded choices key on
 * them), without a locked instruction while one thread publishes (publish_number.c).
 *
 * Owner-thread numbering, as biased locks and userspace RCU do it: the first thread that
 * publishes owns the count and numbers with a plain load and store, marking "in
 * numbering" around them with plain stores and a compiler barrier. A second thread
 * switches the count to shared: it marks it switching, issues membarrier(2)
 * (MEMBARRIER_CMD_PRIVATE_EXPEDITED: every running thread of the process passes a full
 * fence, which turns the owner's compiler barrier into one), waits for the owner to
 * leave its numbering, marks it shared; from then on every thread (the owner too) takes
 * its number with atomic_fetch_add. Where membarrier is missing (an old kernel, a
 * seccomp filter), counts start shared. */
#ifndef FP_PUBLISH_NUMBER_H_
#define FP_PUBLISH_NUMBER_H_

#include <stdatomic.h>
#include <stdint.h>

enum { FP_NUMBER_OWNED = 0, FP_NUMBER_SWITCHING = 1, FP_NUMBER_SHARED = 2 };

struct fp_publish_number {
  _Atomic uint64_t count;  /* the numbers given so far */
  void * _Atomic owner;  /* the owning thread's thread pointer, NULL before the first */
  atomic_int mode;  /* FP_NUMBER_OWNED, _SWITCHING, _SHARED */
  atomic_int owner_numbering;  /* 1 while the owner is between its load and its store */
};

/* A fresh count (nothing numbered): owned by the first thread that numbers, or shared
 * from the start without membarrier. Registers the process for membarrier once. */
void fp_publish_number_init(struct fp_publish_number * number);

/* The next number for a thread that is not the count's owner (or that found it
 * switching): claims an unowned count, switches an owned one to shared. */
uint64_t fp_publish_number_slow(struct fp_publish_number * number);

/* The owner's path for a thread that owns the count (fp_publish_number_owned found it
 * once: ownership never moves, only the mode does): 1 with *next the next number (from
 * 1), plain loads and stores and no fence; 0 (nothing taken) once it is being switched
 * or shared: fp_publish_number_slow then. */
static inline int fp_publish_number_as_owner(struct fp_publish_number * number,
  uint64_t * next)
{
  atomic_store_explicit(&number->owner_numbering, 1, memory_order_relaxed);
  /* A compiler barrier only: a switcher's membarrier makes it a full fence, so either
   * the switcher sees the mark or this load sees the switch. */
  atomic_signal_fence(memory_order_seq_cst);
  int owned = atomic_load_explicit(&number->mode, memory_order_relaxed) == FP_NUMBER_OWNED;
  if (owned) {
    *next = atomic_load_explicit(&number->count, memory_order_relaxed) + 1;
    atomic_store_explicit(&number->count, *next, memory_order_relaxed);
  }
  /* Release: a switcher that sees the mark gone sees the count. */
  atomic_store_explicit(&number->owner_numbering, 0, memory_order_release);
  return owned;
}

/* As fp_publish_number_as_owner, for any thread: 0 too when this thread does not own
 * the count. Apart from the slow path so a caller can keep that out of line. */
static inline int fp_publish_number_owned(struct fp_publish_number * number, uint64_t * next)
{
  return atomic_load_explicit(&number->owner, memory_order_relaxed) ==
         __builtin_thread_pointer() && fp_publish_number_as_owner(number, next);
}

/* The thread pointer of the count's owner (fixed once claimed), or NULL. */
static inline void * fp_publish_number_owner(struct fp_publish_number * number)
{
  return atomic_load_explicit(&number->owner, memory_order_relaxed);
}

/* The next number (from 1), each given once whichever thread asks. */
static inline uint64_t fp_publish_number_next(struct fp_publish_number * number)
{
  uint64_t next;
  return fp_publish_number_owned(number, &next) ? next : fp_publish_number_slow(number);
}

#endif  /* FP_PUBLISH_NUMBER_H_ */
