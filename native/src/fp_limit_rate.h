/* limit_rate at a native publisher (limit_rate.c). */
#ifndef FP_LIMIT_RATE_H_
#define FP_LIMIT_RATE_H_

#include <stdint.h>

/* 1 if a limit_rate fault on topic (applying to node) drops the publisher's message now
 * (counted by that limit; the limits after it do not see it). bases/serials: the
 * publisher's words (fp_publisher_word), its buckets. */
int fp_limit_rate_drops(const char * topic, const char * node, uint64_t * bases,
  uint64_t * serials);

/* As fp_limit_rate_drops at a subscription (the limit_rate faults at the subscriptions):
 * words/serials are the subscription's buckets. */
int fp_limit_rate_drops_received(const char * topic, const char * node,
  int64_t source_timestamp, uint64_t * words, uint64_t * serials);

#endif  /* FP_LIMIT_RATE_H_ */
