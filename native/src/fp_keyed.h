/* State a kind keeps per (fault, publisher) (reorder's lines, limit_bandwidth's links):
 * a list of structs that start with struct fp_keyed, under the kind's own lock. */
#ifndef FP_KEYED_H_
#define FP_KEYED_H_

#include <stddef.h>
#include <stdint.h>

struct fp_keyed {
  uint64_t fault_serial;
  const void * publisher;
  struct fp_keyed * next;
};

/* The entry of (fault_serial, publisher) in *list; if there is none, a new one of size
 * bytes (zeroed, its key set) when create, else NULL. NULL too when out of memory. */
void * fp_keyed_find(struct fp_keyed ** list, uint64_t fault_serial, const void * publisher,
  size_t size, int create);

/* Unlinks the entries of publisher, or with publisher NULL those of fault_serial; they
 * are returned as a list (linked by next) for the caller to end. */
struct fp_keyed * fp_keyed_take(struct fp_keyed ** list, uint64_t fault_serial,
  const void * publisher);

#endif  /* FP_KEYED_H_ */
