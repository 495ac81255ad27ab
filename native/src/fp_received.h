/* The subscriber placement's holding kinds in a native process (subscriber_chain.c):
 * duplicate, limit_bandwidth, reorder and delay at this process's subscriptions, for a
 * topic some publisher of which has no agent, as the Python agent's subscriber chain
 * (topic_chain.TopicChain.receive) runs them. A message such a fault applies to is
 * serialized when taken and passes the stages in the chain's order (duplicate,
 * limit_bandwidth, reorder, delay); what leaves them waits, in order, in its
 * subscription's ready line, and the next takes hand it out (rmw_take*). The node is
 * woken for what falls due by rmw_wait (wait.c). limit_rate at a subscription is a drop
 * (fp_rx_rate_limited). */
#ifndef FP_RECEIVED_H_
#define FP_RECEIVED_H_

#include <stdint.h>

#include <rmw/rmw.h>

#include "fp_faults.h"

/* Makes proto (a kind's fault) the subscriber placement's: kind received_kind, its draws
 * keyed on what every subscriber sees of a message (stream's "rx" base), messages
 * published before now passing it. 0, or -1 when the key does not fit. */
int fp_received_fault(struct fp_fault * proto, enum fp_kind received_kind, const char * topic,
  const char * stream);

/* 1 when a message published at source_timestamp (0: unknown) passes fault unfaulted (it
 * was published before the fault's installation). */
int fp_received_before(const struct fp_fault * fault, int64_t source_timestamp);

/* A subscription is created or destroyed (its held messages are discarded). */
void fp_rx_created(const rmw_subscription_t * subscription, const char * node,
  const rosidl_message_type_support_t * type_support);
void fp_rx_destroyed(const rmw_subscription_t * subscription);

/* 1 if a limit_rate at subscription drops the message just taken (info; counted). */
int fp_rx_rate_limited(const rmw_subscription_t * subscription, const char * topic,
  const char * node, const rmw_message_info_t * info);

/* The message subscription just took and kept (typed, or serialized; neither: a dynamic
 * take, which passes): FP_PASS to hand it out now (no holding fault applies and nothing
 * waits before it), else FP_CONSUMED (it entered the stages; fp_rx_serve hands out what
 * leaves them). */
int fp_rx_admit(const rmw_subscription_t * subscription, const void * ros_message,
  const rmw_serialized_message_t * serialized, const rmw_message_info_t * info);

/* Hands out the first message due at subscription into ros_message (deserialized) or
 * serialized, with its info (if info is not NULL): 1 if one was, 0 if none is due, -1
 * when it could not be deserialized (it is discarded). */
int fp_rx_serve(const rmw_subscription_t * subscription, void * ros_message,
  rmw_serialized_message_t * serialized, rmw_message_info_t * info);

/* 1 while some subscription holds or has ready messages (rmw_wait's fast test). */
int fp_rx_holding(void);

/* For a wait set's subscriptions (their data pointers): the nanoseconds until the first
 * of their messages falls due (0: one is ready now), -1 if none holds anything. */
int64_t fp_rx_wait_plan(void * const * subscriptions, size_t count);

/* 1 if the subscription of data pointer data has a message ready now. */
int fp_rx_ready(const void * data);

/* A holding fault at the subscriptions is gone (kinds.c's removal hooks). */
void fp_rx_removed(const struct fp_fault * fault);

/* Every held message at the subscriptions is due now, in order (the fail-safe). */
void fp_rx_release_all(void);

#endif  /* FP_RECEIVED_H_ */
