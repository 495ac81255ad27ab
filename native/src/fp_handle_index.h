/* A map from an rmw handle (a publisher's pointer) to its registry entry that the publish
 * path reads without a lock (handle_index.c).
 *
 * Open addressing, linear probing, on a table of 2^bits slots, each slot an atomic key
 * and an atomic value. Writers (put, remove) hold the registry's own lock; a lookup takes
 * none and never dereferences a slot's value unless its key is the handle asked for, a
 * live handle (rmw forbids publishing on a publisher being destroyed), so a destroyed
 * entry may be freed as soon as remove returns. A table outgrown is replaced and kept
 * (a lookup may still be probing it); tables grow only with the number of live handles,
 * never with their churn, so what is kept stays below the current table's size. */
#ifndef FP_HANDLE_INDEX_H_
#define FP_HANDLE_INDEX_H_

#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>

struct fp_handle_slot {
  _Atomic(const void *) key;  /* NULL: never used (ends a probe); a removed one: a tombstone */
  void * _Atomic value;
};

struct fp_handle_table {
  unsigned bits;
  size_t live;  /* writers only */
  struct fp_handle_table * retired;  /* the table this one replaced */
  struct fp_handle_slot slots[];
};

struct fp_handle_index {
  struct fp_handle_table * _Atomic table;
};

static inline size_t fp_handle_slot_of(const void * handle, unsigned bits)
{
  /* Fibonacci hashing: handles are malloc'd, their low bits alike. */
  return (size_t)((((uintptr_t)handle >> 4) * UINT64_C(0x9E3779B97F4A7C15)) >> (64 - bits));
}

/* The value put for handle, or NULL. Lock-free: acquire loads only. */
static inline void * fp_handle_index_find(struct fp_handle_index * index, const void * handle)
{
  struct fp_handle_table * table = atomic_load_explicit(&index->table, memory_order_acquire);
  if (table == NULL) {
    return NULL;
  }
  size_t mask = ((size_t)1 << table->bits) - 1;
  size_t slot = fp_handle_slot_of(handle, table->bits);
  for (size_t probed = 0; probed <= mask; ++probed, slot = (slot + 1) & mask) {
    const void * key = atomic_load_explicit(&table->slots[slot].key, memory_order_acquire);
    if (key == handle) {
      return atomic_load_explicit(&table->slots[slot].value, memory_order_relaxed);
    }
    if (key == NULL) {
      return NULL;
    }
  }
  return NULL;
}

/* Under the caller's writer lock: handle -> value (handle not in the index). 0, or -1
 * when memory is short (nothing changed). */
int fp_handle_index_put(struct fp_handle_index * index, const void * handle, void * value);

/* Under the caller's writer lock: handle forgotten (if it was there). */
void fp_handle_index_remove(struct fp_handle_index * index, const void * handle);

#endif  /* FP_HANDLE_INDEX_H_ */
