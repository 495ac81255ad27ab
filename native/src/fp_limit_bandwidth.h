/* limit_bandwidth at a native publisher (limit_bandwidth.c). */
#ifndef FP_LIMIT_BANDWIDTH_H_
#define FP_LIMIT_BANDWIDTH_H_

#include <rmw/rmw.h>

#include "fp_faults.h"

#define FP_LINK_FREE 0     /* the link is free: pass the message on now */
#define FP_LINK_TAKEN 1    /* queued behind the link (held until it frees) or overflowed */

/* The limit_bandwidth stage for a message of publisher (of node, on topic): FP_LINK_FREE,
 * or FP_LINK_TAKEN when it waits for the link (handed to the delay line, through the
 * stages after it) or the link's FIFO is full (dropped, counted overflowed). Exactly one
 * of ros_message and serialized is given; its CDR size is its serialized length. */
int fp_limit_bandwidth_publish(const rmw_publisher_t * publisher, const char * topic,
  const char * node, const rosidl_message_type_support_t * type_support,
  const void * ros_message, const rmw_serialized_message_t * serialized);

/* BandwidthLimit.reserve for a message of size bytes of stream (a publisher, or a
 * subscription) at the limit_bandwidth faults of kind (at the publishers or at the
 * subscriptions) on topic for node: FP_LINK_TAKEN when the link's FIFO is full (counted
 * overflowed), else FP_LINK_FREE with *wait_s how long it waits for the link (0: it goes
 * now; counted delayed otherwise) and *serial the fault's. */
int fp_limit_bandwidth_reserve(enum fp_kind kind, const void * stream, const char * topic,
  const char * node, size_t size, int64_t source_timestamp, double * wait_s,
  uint64_t * serial);

/* A limit_bandwidth fault is gone: what waits for its links goes out at once. */
void fp_limit_bandwidth_removed(const struct fp_fault * fault);

/* Forgets the links of stream, a publisher or a subscription (it is being destroyed). */
void fp_limit_bandwidth_forget(const void * stream);

#endif  /* FP_LIMIT_BANDWIDTH_H_ */
