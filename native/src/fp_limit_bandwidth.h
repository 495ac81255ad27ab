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

/* A limit_bandwidth fault is gone: what waits for its links goes out at once. */
void fp_limit_bandwidth_removed(const struct fp_fault * fault);

/* Forgets publisher's links (it is being destroyed). */
void fp_limit_bandwidth_forget(const rmw_publisher_t * publisher);

#endif  /* FP_LIMIT_BANDWIDTH_H_ */
