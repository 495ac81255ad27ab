/* See fp_keyed.h. */
#include "fp_keyed.h"

#include <stdlib.h>

void * fp_keyed_find(struct fp_keyed ** list, uint64_t fault_serial, const void * publisher,
  size_t size, int create)
{
  for (struct fp_keyed * k = *list; k != NULL; k = k->next) {
    if (k->fault_serial == fault_serial && k->publisher == publisher) {
      return k;
    }
  }
  struct fp_keyed * k = create ? calloc(1, size) : NULL;
  if (k != NULL) {
    k->fault_serial = fault_serial;
    k->publisher = publisher;
    k->next = *list;
    *list = k;
  }
  return k;
}

struct fp_keyed * fp_keyed_take(struct fp_keyed ** list, uint64_t fault_serial,
  const void * publisher)
{
  struct fp_keyed * taken = NULL;
  for (struct fp_keyed ** at = list; *at != NULL; ) {
    struct fp_keyed * k = *at;
    if (publisher != NULL ? k->publisher == publisher : k->fault_serial == fault_serial) {
      *at = k->next;
      k->next = taken;
      taken = k;
    } else {
      at = &k->next;
    }
  }
  return taken;
}
