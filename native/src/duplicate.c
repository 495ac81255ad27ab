/* duplicate in a native process: a seeded choice (the stream "duplicate", as
 * faultplane_agent.interceptors.duplicate) of a publisher's messages is published twice;
 * the copies go on through the stages after it (reorder, delay), as in the Python
 * agent's chain. */
#include "fp_duplicate.h"

#include <stddef.h>

#include "fp_faults.h"
#include "fp_kinds.h"
#include "fp_received.h"
#include "fp_seeded.h"

#define MAX_COPIES 1024

struct copies {
  int64_t source_timestamp;  /* at a subscription (received): the message's key */
  uint64_t publication_seq;
  int received;
  const char * identity;
  uint64_t seq;
  uint64_t * bases;
  uint64_t * serials;
  int copies;
};

static int visit(struct fp_fault * fault, int slot, void * context)
{
  struct copies * c = context;
  if (c->received && fp_received_before(fault, c->source_timestamp)) {
    return 0;
  }
  int ok = 0;
  int chosen = c->received ?
    fp_chooses_received(fault->base_received, c->source_timestamp, c->publication_seq,
    fault->threshold, fault->all) :
    fp_chooses(fp_publisher_base(fault, slot, "duplicate", c->identity, c->bases, c->serials,
    &ok), c->seq, fault->threshold, fault->all);
  fault->seen += (uint64_t)c->copies;
  if (chosen) {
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
  struct copies c = {0, 0, 0, identity, seq, bases, serials, 1};
  fp_each_fault(FP_KIND_DUPLICATE, topic, node, visit, &c);
  return c.copies;
}

int fp_duplicate_copies_received(const char * topic, const char * node,
  int64_t source_timestamp, uint64_t publication_seq)
{
  struct copies c = {source_timestamp, publication_seq, 1, NULL, 0, NULL, NULL, 1};
  fp_each_fault(FP_KIND_DUPLICATE_RECEIVED, topic, node, visit, &c);
  return c.copies;
}

/* values: <rate> <seed> <salt> */
const char * fp_duplicate_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  struct fp_fault f = {.kind = FP_KIND_DUPLICATE};
  return fp_install_seeded(&f, id, topic, nodes,
           (struct fp_seeded_words){values[0], values[1], values[2]},
           variant == FP_AT_SUBSCRIBERS ? FP_KIND_DUPLICATE_RECEIVED : FP_KIND_NONE,
           "duplicate", NULL);
}
