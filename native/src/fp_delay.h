/* delay's line and scheduler (delay.c). */
#ifndef FP_DELAY_H_
#define FP_DELAY_H_

#include <stdint.h>

#include <rmw/rmw.h>

/* 1 when the message was taken (held, or dropped on a full line), 0 to publish it now.
 * Exactly one of ros_message and serialized is given. */
int fp_delay_publish(const rmw_publisher_t * publisher, const char * topic, const char * node,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized);

#define FP_DELAY_PASSED 0  /* publish it now */
#define FP_DELAY_HELD 1
#define FP_DELAY_FULL 2    /* dropped: the topic's line is full */

/* The calls owner's fault holds are due now (its exit), in order on each line. */
void fp_delay_release_owner(uint64_t owner);

/* Holds a call for ms ± jitter_ms / 2 on line's FIFO (a service's responses:
 * delay_responses.c): release(context) runs from the scheduler thread when it is due
 * (under the line's lock, so fp_delay_forget_endpoint waits for it), drop(context) if
 * endpoint goes first. FP_DELAY_HELD, or FP_DELAY_FULL (the line holds
 * FP_MAX_IN_FLIGHT: nothing was held, the caller keeps context). */
int fp_delay_call_after(const void * endpoint, const char * line, double ms, double jitter_ms,
  void (*release)(void * context), void (*drop)(void * context), void * context);

/* As fp_delay_call_after, for a call a stage ahead of delay holds wait_ms on line, tagged
 * owner (that fault's serial, for fp_delay_release_owner): a message limit_bandwidth
 * queues at a publisher, released through the stages after it (limit_bandwidth.c). */
int fp_delay_call_owned(const void * endpoint, const char * line, double wait_ms,
  uint64_t owner, void (*release)(void * context), void (*drop)(void * context),
  void * context);

/* How many calls line holds (one released has finished its release: the scheduler runs
 * it under the line's lock). */
int fp_delay_line_holds(const char * line);

/* line's calls are let go on a pace that ends within max_drain_ms (0: all now), each
 * never later than it was due, as interceptors/delay.py's DelayLine.close; how many it
 * held. */
int fp_delay_drain_line(const char * line, double max_drain_ms);

/* fp_delay_publish for a held call's release (the scheduler thread, under the line's
 * lock: a release must not take it again): the serialized message through delay. */
int fp_delay_publish_in_release(const rmw_publisher_t * publisher, const char * topic,
  const char * node, const rosidl_message_type_support_t * type_support,
  const rmw_serialized_message_t * serialized);

/* Runs work(context) under the line's lock, as a release runs (it may call
 * fp_delay_publish_in_release): what it holds goes in before any publish after it and
 * no release runs meanwhile (reorder.c's exit). */
void fp_delay_locked(void (*work)(void * context), void * context);

/* Drops the calls endpoint has held (it is being destroyed). */
void fp_delay_forget_endpoint(const void * endpoint);

/* Discards what publisher has held (it is being destroyed). */
void fp_delay_forget(const rmw_publisher_t * publisher);

/* 1 while the line holds a message (a publish must queue behind it on its topic). */
int fp_delay_holding(void);

/* Makes every held message due now, in order (the fail-safe). */
void fp_delay_release_all(void);

#endif  /* FP_DELAY_H_ */
