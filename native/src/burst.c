/* See fp_burst.h. The bounds are computed with the same double expressions as
 * BurstChoice's (IEEE doubles round alike in C and Python). */
#include "fp_burst.h"

#include <stddef.h>

#include "fp_faults.h"
#include "fp_kinds.h"
#include "fp_parse.h"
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

/* ------------------------------------------------------------------ install (fp_kinds.h) */

/* values: <rate> <burst> <seed> <salt>; the bounds are the rulebook's (rules.MAX_BURST). */
static const char * install(const char * id, const char * topic, char ** values,
  const char * nodes, int received)
{
  double rate = 0.0, burst = 1.0;
  long long seed = 0, salt = 0;
  if (!fp_parse_number(values[0], 0.0, 1.0, &rate)) {
    return "rate must be a number in [0, 1]";
  }
  if (!fp_parse_number(values[1], 1.0, 1000.0, &burst)) {
    return "burst must be a number in [1, 1000]";
  }
  if (!fp_parse_integer(values[2], &seed) || !fp_parse_integer(values[3], &salt)) {
    return "seed and salt must be integers";
  }
  struct fp_fault f = {.kind = received ? FP_KIND_DROP_RECEIVED : FP_KIND_DROP, .seed = seed,
    .salt = salt, .bursty = 1};
  fp_burst_init(&f.chain, rate, burst);
  f.threshold = f.chain.threshold;
  f.all = f.chain.all;
  if (received) {
    int ok = 0;
    f.since_ns = fp_wall_ns();
    f.base_received = fp_identity_base(seed, topic, salt, "", "rx", &ok);
    if (!ok) {
      return "the fault's key is too long";
    }
  }
  return fp_install_fault(&f, id, topic, nodes) == 0 ? NULL : "fault table full";
}

const char * fp_burst_install(const char * id, const char * topic, char ** values,
  const char * nodes)
{
  return install(id, topic, values, nodes, 0);
}

const char * fp_burst_received_install(const char * id, const char * topic, char ** values,
  const char * nodes)
{
  return install(id, topic, values, nodes, 1);
}
