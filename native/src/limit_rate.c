/* limit_rate in a native process, as faultplane_agent.interceptors.limit_rate at a
 * publisher: one token bucket per (fault, publisher) holding one token, and a pass
 * forgives half a period of lateness, so the long-run rate is hz whatever the
 * publisher's own period (passed messages at least 1 / (2 hz) apart). The bucket is the
 * publisher's word for the fault's slot: the monotonic time (ns) its next token is due. */
#include "fp_limit_rate.h"

#include <stddef.h>
#include <stdlib.h>
#include <time.h>

#include "fp_faults.h"
#include "fp_kinds.h"
#include "fp_parse.h"
#include "fp_received.h"
#include "fp_schedule.h"

#define FORGIVEN_PERIODS 0.5  /* the Python stage's FORGIVEN_PERIODS */
#define MAX_RATE_HZ 100000.0  /* rules.MAX_RATE_HZ */

struct buckets {
  int64_t source_timestamp;  /* at a subscription: a message older than the fault passes */
  uint64_t * bases;
  uint64_t * serials;
  uint64_t now_ns;
};

static uint64_t monotonic_ns(void)
{
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (uint64_t)now.tv_sec * 1000000000ULL + (uint64_t)now.tv_nsec;
}

/* RateBucket.admits, per fault (under the table's lock): 1 once a limit drops. */
static int visit(struct fp_fault * fault, int slot, void * context)
{
  struct buckets * b = context;
  if (fp_received_before(fault, b->source_timestamp)) {
    return 0;
  }
  int fresh = 0;
  uint64_t * due = fp_publisher_word(fault, slot, b->bases, b->serials, &fresh);
  uint64_t period = (uint64_t)(1e9 / fault->hz);
  fault->seen += 1;
  if (fresh) {
    *due = b->now_ns + period;
    return 0;
  }
  if (b->now_ns < *due) {
    fault->dropped += 1;
    return 1;
  }
  uint64_t forgiven = (uint64_t)(FORGIVEN_PERIODS * (double)period);
  uint64_t earliest = b->now_ns > forgiven ? b->now_ns - forgiven : 0;
  *due = (*due > earliest ? *due : earliest) + period;
  return 0;
}

int fp_limit_rate_drops(const char * topic, const char * node, uint64_t * bases,
  uint64_t * serials)
{
  struct buckets b = {0, bases, serials, monotonic_ns()};
  return fp_each_fault(FP_KIND_LIMIT_RATE, topic, node, visit, &b);
}

static void set_hz(struct fp_fault * fault, double hz)
{
  fault->hz = hz;
}

int fp_limit_rate_drops_received(const char * topic, const char * node,
  int64_t source_timestamp, uint64_t * words, uint64_t * serials)
{
  struct buckets b = {source_timestamp, words, serials, monotonic_ns()};
  return fp_each_fault(FP_KIND_LIMIT_RATE_RECEIVED, topic, node, visit, &b);
}

/* values: <hz>, in (0, rules.MAX_RATE_HZ] */
const char * fp_limit_rate_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  double hz = 0.0;
  struct fp_schedule * schedule = NULL;
  const char * refused = fp_parse_value(id, values[0], 0.0, MAX_RATE_HZ, 1,
      "hz must be a number in (0, 100000]", &hz, &schedule);
  if (refused != NULL) {
    return refused;
  }
  struct fp_fault f = {.kind = FP_KIND_LIMIT_RATE, .hz = hz};
  if (variant == FP_AT_SUBSCRIBERS &&
    fp_received_fault(&f, FP_KIND_LIMIT_RATE_RECEIVED, topic, "") != 0)
  {
    free(schedule);
    return "the fault's key is too long";
  }
  return fp_follow_schedule(fp_install_fault(&f, id, topic, nodes), id, schedule, set_hz);
}
