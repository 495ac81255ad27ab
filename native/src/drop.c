/* drop's install lines (fp_kinds.h: drop, droprx, burst, burstrx); its decisions are
 * the fault table's (fp_drop_decision, fp_drop_received in fp_faults.c), with bursts the
 * Gilbert chain of burst.c. */
#include <stddef.h>

#include "fp_burst.h"
#include "fp_faults.h"
#include "fp_kinds.h"
#include "fp_parse.h"
#include "fp_seeded.h"

/* values: <rate> [<burst>] <seed> <salt>; burst's bounds are the rulebook's
 * (rules.MAX_BURST). */
const char * fp_drop_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  int bursty = (variant & FP_DROP_BURSTY) != 0, received = (variant & FP_DROP_RECEIVED) != 0;
  double rate = 0.0, burst = 1.0;
  long long seed = 0, salt = 0;
  if (bursty) {  /* the Gilbert chain's odds follow from one long-run rate (rules) */
    const char * refused = fp_parse_choice(values[0], values[2], values[3], &rate, &seed,
        &salt);
    if (refused != NULL) {
      return refused;
    }
    if (!fp_parse_number(values[1], 1.0, 1000.0, &burst)) {
      return "burst must be a number in [1, 1000]";
    }
  } else {
    struct fp_fault f = {.kind = FP_KIND_DROP};
    return fp_install_seeded(&f, id, topic, nodes,
             (struct fp_seeded_words){values[0], values[1], values[2]},
             received ? FP_KIND_DROP_RECEIVED : FP_KIND_NONE, "", NULL);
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
