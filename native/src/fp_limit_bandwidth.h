/* limit_bandwidth at a native publisher (limit_bandwidth.c). */
#ifndef FP_LIMIT_BANDWIDTH_H_
#define FP_LIMIT_BANDWIDTH_H_

#include <stdint.h>

#include <rmw/rmw.h>

#include "fp_faults.h"

#define FP_LINK_FREE 0     /* the link is free: pass the message on now */
#define FP_LINK_TAKEN 1    /* queued behind the link (held until it frees) or overflowed */

/* Passes a message the link let go on to the stages after limit_bandwidth (reorder, delay,
 * the middleware): seq is its publisher's number. Run by the delay scheduler's thread,
 * under its line's lock (fp_delay_publish_in_release). */
typedef void (*fp_link_onward)(const rmw_serialized_message_t * message, uint64_t seq,
  void * context);

/* The limit_bandwidth stage for message seq of publisher (identity, of node, on topic):
 * FP_LINK_FREE to pass it on now, or FP_LINK_TAKEN when it waits for the link (queued,
 * serialized, on the link's line of the delay scheduler, then passed to onward(context)
 * at its start, in order) or the link's FIFO is full (dropped, counted overflowed). A
 * message also waits while the link's line holds one (its exit released them and they
 * are going out), so nothing overtakes. Exactly one of ros_message and serialized is
 * given; its CDR size is its serialized length. */
int fp_limit_bandwidth_publish(const rmw_publisher_t * publisher, const char * topic,
  const char * node, const char * identity, uint64_t seq,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized, fp_link_onward onward, void * context);

/* BandwidthLimit.reserve for a message of size bytes of stream (a publisher, or a
 * subscription) at the limit_bandwidth faults of kind (at the publishers or at the
 * subscriptions) on topic for node: FP_LINK_TAKEN when the link's FIFO is full (counted
 * overflowed), else FP_LINK_FREE with *wait_s how long it waits for the link (0: it goes
 * now; counted delayed and waiting otherwise, until fp_limit_bandwidth_let_go) and
 * *serial the fault's. */
int fp_limit_bandwidth_reserve(enum fp_kind kind, const void * stream, const char * topic,
  const char * node, size_t size, int64_t source_timestamp, double * wait_s,
  uint64_t * serial);

/* A message that waited for stream's link of the fault serial is let go (the link
 * counts it waiting until then): its line's release, or at a subscription its FIFO's. */
void fp_limit_bandwidth_let_go(uint64_t serial, const void * stream);

/* A limit_bandwidth fault is gone: what waits for its links goes out at once. */
void fp_limit_bandwidth_removed(const struct fp_fault * fault);

/* Forgets the links of stream, a publisher or a subscription (it is being destroyed). */
void fp_limit_bandwidth_forget(const void * stream);

#endif  /* FP_LIMIT_BANDWIDTH_H_ */
