/* A message kept for later (delay.c, reorder.c): its serialized form, owned. */
#ifndef FP_SERIALIZED_H_
#define FP_SERIALIZED_H_

#include <rmw/rmw.h>

/* Initialises out with a copy of serialized, or else ros_message serialized (exactly one
 * is given); RMW_RET_OK, or an error with out released. */
rmw_ret_t fp_serialized_copy(rmw_serialized_message_t * out,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized);

/* Releases a message fp_serialized_copy made. */
void fp_serialized_discard(rmw_serialized_message_t * message);

#endif  /* FP_SERIALIZED_H_ */
