/* limit_bandwidth in a native process, as faultplane_agent.interceptors.limit_bandwidth
 * at a publisher: each (fault, publisher) is a link busy for size / bytes_per_s after a
 * message starts through it (size: the message's serialized, CDR, length). A message
 * that finds it free passes at once; one that finds it busy waits, in order, in a FIFO
 * of at most queue messages (beyond which it is dropped, overflowed). The FIFO is a line
 * of the process's delay scheduler (delay.c), one per publisher: a waiting message is
 * held there until its start, then goes on through the stages after this one (reorder,
 * then delay, which may hold it further), from the scheduler thread, as the Python
 * chain's release does; a message that finds the link free while its line still holds
 * one goes behind it. At the fault's exit what still waits goes on at once. The link
 * counts its waiting messages until they are let go (the Python DelayLine.in_flight),
 * not until their start times: one due but not let go yet still waits, so a message
 * behind it is counted delayed (and the queue bound counts it), as in the Python stage. */
#include "fp_limit_bandwidth.h"

#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "fp_delay.h"
#include "fp_keyed.h"
#include "fp_kinds.h"
#include "fp_parse.h"
#include "fp_received.h"
#include "fp_schedule.h"
#include "fp_serialized.h"

#define MAX_QUEUE 1024        /* rules.MAX_BANDWIDTH_QUEUE */
#define MAX_BYTES_PER_S 10e9  /* rules.MAX_BYTES_PER_S */

struct link {
  struct fp_keyed key;  /* (fault, publisher) */
  double free_at;       /* monotonic seconds */
  int waiting;          /* queued for it, not let go yet (fp_limit_bandwidth_let_go) */
};

static struct fp_keyed * links;  /* struct link */
static pthread_mutex_t links_lock = PTHREAD_MUTEX_INITIALIZER;

static double monotonic_now(void)
{
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (double)now.tv_sec + (double)now.tv_nsec / 1e9;
}

struct reservation {
  const void * stream;  /* the publisher, or the subscription (subscriber_chain.c) */
  size_t size;
  int64_t source_timestamp;  /* at a subscription: a message older than the fault passes */
  double now;
  double wait_s;       /* out: how long the message waits (0: it goes now) */
  uint64_t serial;     /* out: the fault's, the held message's owner */
  int overflowed;      /* out */
};

/* BandwidthLimit.reserve (under the table's lock); one limit per topic (rules.KINDS). */
static int visit(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  struct reservation * r = context;
  if (fp_received_before(fault, r->source_timestamp)) {
    return 0;
  }
  pthread_mutex_lock(&links_lock);
  struct link * l = fp_keyed_find(&links, fault->serial, r->stream, sizeof *l, 1);
  if (l == NULL) {
    pthread_mutex_unlock(&links_lock);
    return 1;  /* no memory: unfaulted */
  }
  double busy_s = (double)r->size / fault->bytes_per_s;
  r->serial = fault->serial;
  fault->seen += 1;
  if (l->free_at <= r->now && l->waiting == 0) {
    l->free_at = r->now + busy_s;
  } else if (l->waiting >= fault->queue) {
    fault->overflowed += 1;
    r->overflowed = 1;
  } else {
    double start = l->free_at > r->now ? l->free_at : r->now;
    l->free_at = start + busy_s;
    l->waiting += 1;
    fault->delayed += 1;
    r->wait_s = start > r->now ? start - r->now : 1e-9;  /* behind one due, not yet out */
  }
  pthread_mutex_unlock(&links_lock);
  return 1;
}

static int applies(struct fp_fault * fault, int slot, void * context)
{
  (void)fault; (void)slot; (void)context;
  return 1;
}

void fp_limit_bandwidth_let_go(uint64_t serial, const void * stream)
{
  pthread_mutex_lock(&links_lock);
  struct link * l = fp_keyed_find(&links, serial, stream, sizeof *l, 0);
  if (l != NULL && l->waiting > 0) {
    l->waiting -= 1;
  }
  pthread_mutex_unlock(&links_lock);
}

int fp_limit_bandwidth_reserve(enum fp_kind kind, const void * stream, const char * topic,
  const char * node, size_t size, int64_t source_timestamp, double * wait_s,
  uint64_t * serial)
{
  struct reservation r = {stream, size, source_timestamp, monotonic_now(), 0.0, 0, 0};
  int verdict = FP_LINK_FREE;
  if (fp_each_fault(kind, topic, node, visit, &r) && r.overflowed) {
    verdict = FP_LINK_TAKEN;
  }
  *wait_s = r.wait_s;
  *serial = r.serial;
  return verdict;
}

/* A message queued for a publisher's link, on the delay scheduler's line of the link. */
struct link_call {
  rmw_serialized_message_t message;
  const rmw_publisher_t * publisher;
  uint64_t serial;  /* its link's fault (0: not counted waiting, the link was free) */
  uint64_t seq;
  fp_link_onward onward;
  void * context;
};

static void link_call_drop(void * context)
{
  struct link_call * call = context;
  fp_serialized_discard(&call->message);
  free(call);
}

/* The link frees for it (the scheduler thread, under the line's lock): on through the
 * stages after limit_bandwidth, in the line's order. */
static void link_call_release(void * context)
{
  struct link_call * call = context;
  if (call->serial != 0) {
    fp_limit_bandwidth_let_go(call->serial, call->publisher);  /* as the line pops it */
  }
  call->onward(&call->message, call->seq, call->context);
  link_call_drop(call);
}

/* The link's line was full: the message counted delayed overflowed instead. */
static int count_full(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  const uint64_t * counted_delayed = context;
  if (*counted_delayed != 0) {
    fault->delayed -= 1;
  }
  fault->overflowed += 1;
  return 1;
}

int fp_limit_bandwidth_publish(const rmw_publisher_t * publisher, const char * topic,
  const char * node, const char * identity, uint64_t seq,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized, fp_link_onward onward, void * context)
{
  /* The publisher's link line: "link:<identity> <topic>" (no topic has a space). */
  char line[FP_NAME_SIZE];
  snprintf(line, sizeof line, "link:%s %s", identity, topic);
  int limited = fp_each_fault(FP_KIND_LIMIT_BANDWIDTH, topic, node, applies, NULL);
  /* With no limit, a message still goes behind what the link holds (its exit released
   * it, and the scheduler is letting it go): nothing overtakes. */
  if (!limited && !fp_delay_line_holds(line)) {
    return FP_LINK_FREE;  /* not serialized for a size nobody reads */
  }
  struct link_call * call = calloc(1, sizeof *call);
  if (call == NULL ||
    fp_serialized_copy(&call->message, type_support, ros_message, serialized) != RMW_RET_OK)
  {
    free(call);
    return FP_LINK_FREE;  /* no memory, or not serializable: unfaulted rather than lost */
  }
  double wait_s = 0.0;
  uint64_t serial = 0;
  int verdict = limited ? fp_limit_bandwidth_reserve(FP_KIND_LIMIT_BANDWIDTH, publisher, topic,
      node, call->message.buffer_length, 0, &wait_s, &serial) : FP_LINK_FREE;
  if (verdict == FP_LINK_FREE && wait_s <= 0.0 && !fp_delay_line_holds(line)) {
    link_call_drop(call);
    return FP_LINK_FREE;  /* the link free and nothing queued for it: on now */
  }
  if (verdict == FP_LINK_FREE) {
    /* Queued (behind one not yet let go, if its wait is 0): let go at its start, from
     * the scheduler thread, through the stages after this one (reorder, delay). */
    uint64_t waiting_on = wait_s > 0.0 ? serial : 0;  /* reserve counted it waiting */
    *call = (struct link_call){call->message, publisher, waiting_on, seq, onward, context};
    if (fp_delay_call_owned(publisher, line, wait_s * 1000.0, serial, link_call_release,
      link_call_drop, call) == FP_DELAY_HELD)
    {
      return FP_LINK_TAKEN;
    }
    if (waiting_on != 0) {
      fp_limit_bandwidth_let_go(serial, publisher);
    }
    fp_each_fault(FP_KIND_LIMIT_BANDWIDTH, topic, node, count_full, &waiting_on);
  }
  link_call_drop(call);
  return FP_LINK_TAKEN;
}

static void end_links(uint64_t fault_serial, const void * stream)
{
  pthread_mutex_lock(&links_lock);
  struct fp_keyed * taken = fp_keyed_take(&links, fault_serial, stream);
  pthread_mutex_unlock(&links_lock);
  while (taken != NULL) {
    struct fp_keyed * gone = taken;
    taken = taken->next;
    free(gone);
  }
}

void fp_limit_bandwidth_removed(const struct fp_fault * fault)
{
  if (fault->kind == FP_KIND_LIMIT_BANDWIDTH_RECEIVED) {
    end_links(fault->serial, NULL);  /* what waits at the subscriptions: fp_rx_removed */
  }
  if (fault->kind != FP_KIND_LIMIT_BANDWIDTH) {
    return;
  }
  end_links(fault->serial, NULL);
  fp_delay_release_owner(fault->serial);  /* its links' lines: on through the stages now */
}

void fp_limit_bandwidth_forget(const void * stream)
{
  end_links(0, stream);
}

static void set_bytes_per_s(struct fp_fault * fault, double bytes_per_s)
{
  fault->bytes_per_s = bytes_per_s;
}

/* values: <bytes_per_s> <queue>, the rulebook's bounds */
const char * fp_limit_bandwidth_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  double bytes_per_s = 0.0;
  long long queue = 0;
  if (!fp_parse_integer(values[1], &queue) || queue < 0 || queue > MAX_QUEUE) {
    return "queue must be an integer in [0, 1024]";
  }
  struct fp_schedule * schedule = NULL;
  const char * refused = fp_parse_value(id, values[0], 0.0, MAX_BYTES_PER_S, 1,
      "bytes_per_s must be a number in (0, 1e10]", &bytes_per_s, &schedule);
  if (refused != NULL) {
    return refused;
  }
  struct fp_fault f = {.kind = FP_KIND_LIMIT_BANDWIDTH, .bytes_per_s = bytes_per_s,
    .queue = (int)queue};
  if (variant == FP_AT_SUBSCRIBERS &&
    fp_received_fault(&f, FP_KIND_LIMIT_BANDWIDTH_RECEIVED, topic, "") != 0)
  {
    free(schedule);
    return "the fault's key is too long";
  }
  return fp_follow_schedule(fp_install_fault(&f, id, topic, nodes), id, schedule,
    set_bytes_per_s);
}
