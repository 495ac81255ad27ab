/* See fp_kinds.h: the table. A new kind appends its row here. */
#include "fp_kinds.h"

#include <string.h>

#include "fp_faults.h"
#include "fp_limit_bandwidth.h"
#include "fp_reorder.h"

static const struct fp_control_kind kinds[] = {
  {"burst", 4, "install burst takes <topic> <rate> <burst> <seed> <salt> <nodes>",
    fp_burst_install},
  {"burstrx", 4, "install burstrx takes <topic> <rate> <burst> <seed> <salt> <nodes>",
    fp_burst_received_install},
  {"duplicate", 3, "install duplicate takes <topic> <rate> <seed> <salt> <nodes>",
    fp_duplicate_install},
  {"reorder", 4, "install reorder takes <topic> <rate> <hold> <seed> <salt> <nodes>",
    fp_reorder_install},
  {"limit_rate", 1, "install limit_rate takes <topic> <hz> <nodes>", fp_limit_rate_install},
  {"limit_bandwidth", 2, "install limit_bandwidth takes <topic> <bytes_per_s> <queue> <nodes>",
    fp_limit_bandwidth_install},
};

const struct fp_control_kind * fp_find_control_kind(const char * name)
{
  for (size_t i = 0; i < sizeof kinds / sizeof kinds[0]; ++i) {
    if (strcmp(kinds[i].name, name) == 0) {
      return &kinds[i];
    }
  }
  return NULL;
}

/* The kinds that hold messages, told when a fault goes (each checks its kind). */
static void (*const removed_hooks[])(const struct fp_fault * fault) = {
  fp_reorder_removed,
  fp_limit_bandwidth_removed,
};

void fp_fault_removed(const struct fp_fault * fault)
{
  for (size_t i = 0; i < sizeof removed_hooks / sizeof removed_hooks[0]; ++i) {
    removed_hooks[i](fault);
  }
}
