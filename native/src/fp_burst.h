/* Burst loss (the Gilbert model) of faultplane_agent.seeded.BurstChoice, bit for bit.
 *
 * A two-state chain over a publisher's sequence numbers, driven by the same per-message
 * draws as independent choices (fp_chooses): draw u_n below the entry bound forces the
 * bad state (chosen), at or above the staying bound forces the good state, in between
 * message n keeps the state of n - 1; message 1 is chosen if u_1 < threshold (the
 * stationary start). A message's state is that of the last forcing draw at or before it,
 * so it is found by looking back (burst draws on average, no state kept): the same
 * answer whenever the fault was installed and whatever order threads publish in. */
#ifndef FP_BURST_H_
#define FP_BURST_H_

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

struct fp_burst {
  uint64_t threshold;  /* the long-run rate's bound (message 1) */
  uint64_t enter;      /* rate / burst */
  uint64_t stay;       /* rate + (1 - rate)(1 - 1/burst) */
  int all;             /* rate 1.0: every message */
  int enter_all;
  int stay_all;
};

/* The chain of long-run rate (in [0, 1]) and burst ratio (>= 1.0; 1.0 gives the very
 * choices of fp_chooses). */
__attribute__((visibility("default"))) void fp_burst_init(struct fp_burst * chain,
  double rate, double burst);

/* 1 if message seq (from 1) of the publisher whose identity base is base is chosen. */
__attribute__((visibility("default"))) int fp_burst_chooses(const struct fp_burst * chain,
  uint64_t base, uint64_t seq);

#ifdef __cplusplus
}
#endif

#endif  /* FP_BURST_H_ */
