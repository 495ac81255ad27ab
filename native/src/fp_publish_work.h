/* The publish path's one idle test (fp_intercept_publish, publishers.c): a count of what
 * can make a publish do anything but its numbering: the faults installed (fp_faults.c),
 * the messages the delay line holds (delay.c) and 1 while a tap is on (tap.c). Each of
 * them keeps its own count as well and changes this one at the same point, so a publish
 * that reads 0 here has no fault, no tap and nothing held to queue behind: one relaxed
 * load of one word where there were three (two of them calls into other files). */
#ifndef FP_PUBLISH_WORK_H_
#define FP_PUBLISH_WORK_H_

#include <stdatomic.h>

extern atomic_int fp_publish_work;  /* defined in fp_faults.c */

static inline void fp_publish_work_add(int n)
{
  atomic_fetch_add(&fp_publish_work, n);
}

static inline int fp_publish_idle(void)
{
  return atomic_load_explicit(&fp_publish_work, memory_order_relaxed) == 0;
}

#endif  /* FP_PUBLISH_WORK_H_ */
