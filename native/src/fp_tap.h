/* The publish tap (tap.c): what a native publisher publishes, before any fault, handed
 * to the relay while a capture records the published stream
 * (mcap_capture(include_published=True)). */
#ifndef FP_TAP_H_
#define FP_TAP_H_

#include <stdatomic.h>
#include <stdint.h>

#include <rmw/rmw.h>

/* At most this many messages, and FP_TAP_QUEUE_BYTES of them, wait for the tap's sender;
 * past either, a message is not tapped and counted dropped (publish never waits). */
#define FP_TAP_QUEUE_MESSAGES 4096
#define FP_TAP_QUEUE_BYTES (64u * 1024u * 1024u)

/* The relay's tap line: topics "*" (every topic), "-" (off) or a list "/a,/b" checked by
 * the caller. On, the tap channel is opened (once); off, what is queued is sent first
 * (at most FP_TAP_DRAIN_MS). NULL, or the refusal. *sent and *dropped: the frames
 * written to the channel and the messages dropped since the process started. */
#define FP_TAP_DRAIN_MS 1000
const char * fp_tap_set(const char * topics, unsigned long long * sent,
  unsigned long long * dropped);

/* The fail-safe's: the tap off at once, without waiting for what is queued (the relay
 * or the coordinator is gone). */
void fp_tap_off(void);

/* Whether any topic is tapped (inline: a relaxed load), asked by a publish that is not
 * idle; the idle test itself is fp_publish_work (fp_publish_work.h), which counts the
 * tap. */
extern atomic_int fp_tap_on;
static inline int fp_tapping(void)
{
  return atomic_load_explicit(&fp_tap_on, memory_order_relaxed);
}

/* The publish path's hook, while fp_tapping(): queues a serialized copy of the message
 * if its topic is tapped. Exactly one of ros_message and serialized is given. */
void fp_tap_publish(const char * topic, const char * type, const char * identity, uint64_t seq,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized);

#endif  /* FP_TAP_H_ */
