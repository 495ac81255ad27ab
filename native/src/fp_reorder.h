/* reorder at a native publisher (reorder.c). */
#ifndef FP_REORDER_H_
#define FP_REORDER_H_

#include <stdint.h>

#include <rmw/rmw.h>

#include "fp_faults.h"

/* Passes a message on to the stages after reorder (delay, then the middleware). */
typedef void (*fp_pass_on)(const void * ros_message, const rmw_serialized_message_t * serialized,
  void * context);

/* The reorder stage for message seq of publisher (identity, of node, on topic): 1 when it
 * was taken (held, or passed on with the held messages due right after it, through
 * pass_on); 0 to pass it on as is. Exactly one of ros_message and serialized is given. */
int fp_reorder_publish(const rmw_publisher_t * publisher, const char * topic, const char * node,
  const char * identity, uint64_t seq, uint64_t * bases, uint64_t * serials,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized, fp_pass_on pass_on, void * context);

/* A reorder fault is gone: what it holds goes on at once through delay (the stage after
 * it), in order per publisher, before any later publish of that publisher. */
void fp_reorder_removed(const struct fp_fault * fault);

/* Discards what publisher has held (it is being destroyed). */
void fp_reorder_forget(const rmw_publisher_t * publisher);

#endif  /* FP_REORDER_H_ */
