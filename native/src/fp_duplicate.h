/* duplicate at a native publisher (duplicate.c). */
#ifndef FP_DUPLICATE_H_
#define FP_DUPLICATE_H_

#include <stdint.h>

/* How many copies of message seq of publisher identity (of node) on topic leave the
 * duplicate faults (1: none chose it); each chooser doubles the copies that reach it and
 * counts them duplicated, as the Python agent's DuplicateStage. bases/serials: the
 * publisher's draw keys (fp_publisher_base). */
int fp_duplicate_copies(const char * topic, const char * node, const char * identity,
  uint64_t seq, uint64_t * bases, uint64_t * serials);

/* As fp_duplicate_copies, at a subscription (the duplicate faults at the subscriptions):
 * the choice keyed on the message's source timestamp and publication sequence number. */
int fp_duplicate_copies_received(const char * topic, const char * node,
  int64_t source_timestamp, uint64_t publication_seq);

#endif  /* FP_DUPLICATE_H_ */
