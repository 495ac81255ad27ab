/* delay's line and scheduler (delay.c). */
#ifndef FP_DELAY_H_
#define FP_DELAY_H_

#include <rmw/rmw.h>

/* 1 when the message was taken (held, or dropped on a full line), 0 to publish it now.
 * Exactly one of ros_message and serialized is given. */
int fp_delay_publish(const rmw_publisher_t * publisher, const char * topic, const char * node,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized);

/* Discards what publisher has held (it is being destroyed). */
void fp_delay_forget(const rmw_publisher_t * publisher);

/* Makes every held message due now, in order (the fail-safe). */
void fp_delay_release_all(void);

#endif  /* FP_DELAY_H_ */
