/* duplicate in a native process: a seeded choice (the stream "duplicate", as
 * faultplane_agent.interceptors.duplicate) of a publisher's messages is published twice;
 * the copies go on through the stages after it (reorder, delay), as in the Python
 * agent's chain. */
#include "fp_duplicate.h"

#include <stddef.h>

#include "fp_faults.h"
#include "fp_kinds.h"
#include "fp_parse.h"
#include "fp_schedule.h"
#include "fp_seeded.h"

#define MAX_COPIES 1024

struct copies {
  const char * identity;
  uint64_t seq;
  uint64_t * bases;
  uint64_t * serials;
  int copies;
};

static int visit(struct fp_fault * fault, int slot, void * context)
{
  struct copies * c = context;
  int ok = 0;
  uint64_t base = fp_publisher_base(fault, slot, "duplicate", c->identity, c->bases,
      c->serials, &ok);
  fault->seen += (uint64_t)c->copies;
  if (fp_chooses(base, c->seq, fault->threshold, fault->all)) {
    fault->duplicated += (uint64_t)c->copies;
    /* The rulebook opens at most 4 duplicates on a topic (16 copies); the bound only
     * keeps a table filled past the rulebook (a forged line) from overflowing. */
    c->copies = c->copies < MAX_COPIES ? c->copies * 2 : c->copies;
  }
  return 0;
}

int fp_duplicate_copies(const char * topic, const char * node, const char * identity,
  uint64_t seq, uint64_t * bases, uint64_t * serials)
{
  struct copies c = {identity, seq, bases, serials, 1};
  fp_each_fault(FP_KIND_DUPLICATE, topic, node, visit, &c);
  return c.copies;
}

/* values: <rate> <seed> <salt> */
const char * fp_duplicate_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  (void)variant;
  double rate = 0.0;
  long long seed = 0, salt = 0;
  struct fp_schedule * schedule = NULL;
  const char * refused = fp_parse_scheduled_choice(id, values[0], values[1], values[2], &rate,
      &schedule, &seed, &salt);
  if (refused != NULL) {
    return refused;
  }
  struct fp_fault f = {.kind = FP_KIND_DUPLICATE, .seed = seed, .salt = salt};
  fp_set_rate(&f, rate);
  return fp_follow_schedule(fp_install_fault(&f, id, topic, nodes), id, schedule, fp_set_rate);
}
