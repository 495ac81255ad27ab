/* The lock-free handle index (see fp_handle_index.h). */
#include <stdlib.h>

#include "fp_handle_index.h"

#define FIRST_BITS 6  /* 64 slots */

/* A removed handle's key: no handle's address, and not NULL (a probe goes on past it). */
static const char tombstone;

static struct fp_handle_table * new_table(unsigned bits)
{
  struct fp_handle_table * table = calloc(1, sizeof *table +
      ((size_t)1 << bits) * sizeof table->slots[0]);
  if (table != NULL) {
    table->bits = bits;
  }
  return table;
}

/* The first slot on handle's probe that is free or a tombstone. A reader probing for
 * another handle that reads the slot mid-write sees a key not its own and goes on. */
static void place(struct fp_handle_table * table, const void * handle, void * value)
{
  size_t mask = ((size_t)1 << table->bits) - 1;
  size_t slot = fp_handle_slot_of(handle, table->bits);
  for (;;) {
    const void * key = atomic_load_explicit(&table->slots[slot].key, memory_order_relaxed);
    if (key == NULL || key == &tombstone) {
      break;
    }
    slot = (slot + 1) & mask;
  }
  /* The value first: a reader that sees the key sees it (release, acquire). */
  atomic_store_explicit(&table->slots[slot].value, value, memory_order_relaxed);
  atomic_store_explicit(&table->slots[slot].key, handle, memory_order_release);
  ++table->live;
}

int fp_handle_index_put(struct fp_handle_index * index, const void * handle, void * value)
{
  struct fp_handle_table * table = atomic_load_explicit(&index->table, memory_order_relaxed);
  /* At most half the slots live: a probe for a live handle stays short, and a free or
   * tombstone slot is always found. */
  if (table == NULL || (table->live + 1) * 2 > ((size_t)1 << table->bits)) {
    struct fp_handle_table * grown = new_table(table == NULL ? FIRST_BITS : table->bits + 1);
    if (grown == NULL) {
      return -1;
    }
    for (size_t slot = 0; table != NULL && slot < ((size_t)1 << table->bits); ++slot) {
      const void * key = atomic_load_explicit(&table->slots[slot].key, memory_order_relaxed);
      if (key != NULL && key != &tombstone) {
        place(grown, key, atomic_load_explicit(&table->slots[slot].value,
          memory_order_relaxed));
      }
    }
    grown->retired = table;  /* kept: a lookup may still be probing it */
    atomic_store_explicit(&index->table, grown, memory_order_release);
    table = grown;
  }
  place(table, handle, value);
  return 0;
}

void fp_handle_index_remove(struct fp_handle_index * index, const void * handle)
{
  struct fp_handle_table * table = atomic_load_explicit(&index->table, memory_order_relaxed);
  if (table == NULL) {
    return;
  }
  size_t mask = ((size_t)1 << table->bits) - 1;
  size_t slot = fp_handle_slot_of(handle, table->bits);
  for (size_t probed = 0; probed <= mask; ++probed, slot = (slot + 1) & mask) {
    const void * key = atomic_load_explicit(&table->slots[slot].key, memory_order_relaxed);
    if (key == handle) {
      atomic_store_explicit(&table->slots[slot].key, (const void *)&tombstone,
        memory_order_release);
      --table->live;
      return;
    }
    if (key == NULL) {
      return;
    }
  }
}
