/* See fp_burst.h. The bounds are computed with the same double expressions as
 * BurstChoice's (IEEE doubles round alike in C and Python). */
#include "fp_burst.h"

#include "fp_seeded.h"

void fp_burst_init(struct fp_burst * chain, double rate, double burst)
{
  chain->threshold = fp_threshold(rate, &chain->all);
  chain->enter = fp_threshold(rate / burst, &chain->enter_all);
  chain->stay = fp_threshold(rate + (1.0 - rate) * (1.0 - 1.0 / burst), &chain->stay_all);
}

int fp_burst_chooses(const struct fp_burst * chain, uint64_t base, uint64_t seq)
{
  if (chain->all) {
    return 1;
  }
  for (uint64_t n = seq; n >= 1; --n) {
    uint64_t draw = fp_mix64(base ^ n);
    if (n == 1) {
      return draw < chain->threshold;  /* the stationary start */
    }
    if (chain->enter_all || draw < chain->enter) {
      return 1;
    }
    if (!chain->stay_all && draw >= chain->stay) {
      return 0;
    }
  }
  return 0;  /* there is no message 0 */
}
