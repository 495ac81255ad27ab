/* See fp_kinds.h: the table. A new kind appends its row here. */
#include "fp_kinds.h"

#include <string.h>

#include "fp_delay_responses.h"
#include "fp_faults.h"
#include "fp_limit_bandwidth.h"
#include "fp_received.h"
#include "fp_reorder.h"

static const struct fp_control_kind kinds[] = {
  {"drop", 3, "install drop takes 8 arguments", fp_drop_install, 0},
  {"droprx", 3, "install droprx takes 8 arguments", fp_drop_install, FP_DROP_RECEIVED},
  {"delay", 2, "install delay takes 7 arguments", fp_delay_install, 0},
  {"burst", 4, "install burst takes <topic> <rate> <burst> <seed> <salt> <nodes>",
    fp_drop_install, FP_DROP_BURSTY},
  {"burstrx", 4, "install burstrx takes <topic> <rate> <burst> <seed> <salt> <nodes>",
    fp_drop_install, FP_DROP_BURSTY | FP_DROP_RECEIVED},
  {"duplicate", 3, "install duplicate takes <topic> <rate> <seed> <salt> <nodes>",
    fp_duplicate_install, 0},
  {"reorder", 4, "install reorder takes <topic> <rate> <hold> <seed> <salt> <nodes>",
    fp_reorder_install, 0},
  {"limit_rate", 1, "install limit_rate takes <topic> <hz> <nodes>", fp_limit_rate_install, 0},
  {"limit_bandwidth", 2, "install limit_bandwidth takes <topic> <bytes_per_s> <queue> <nodes>",
    fp_limit_bandwidth_install, 0},
  /* the service kinds: <topic> is the service's name */
  {"drop_requests", 3, "install drop_requests takes <service> <rate> <seed> <salt> <nodes>",
    fp_drop_requests_install, 0},
  {"drop_requests_sent", 3,
    "install drop_requests_sent takes <service> <rate> <seed> <salt> <nodes>",
    fp_drop_requests_install, FP_DROP_REQUESTS_SENT},
  {"delay_responses", 3,
    "install delay_responses takes <service> <ms> <jitter_ms> <max_drain_ms> <nodes>",
    fp_delay_install, FP_DELAY_RESPONSES},
  /* at the subscriptions (subscriber placement: a publisher of the topic has no agent) */
  {"delayrx", 2, "install delayrx takes 7 arguments", fp_delay_install, FP_AT_SUBSCRIBERS},
  {"duplicaterx", 3, "install duplicaterx takes <topic> <rate> <seed> <salt> <nodes>",
    fp_duplicate_install, FP_AT_SUBSCRIBERS},
  {"reorderrx", 4, "install reorderrx takes <topic> <rate> <hold> <seed> <salt> <nodes>",
    fp_reorder_install, FP_AT_SUBSCRIBERS},
  {"limit_raterx", 1, "install limit_raterx takes <topic> <hz> <nodes>", fp_limit_rate_install,
    FP_AT_SUBSCRIBERS},
  {"limit_bandwidthrx", 2,
    "install limit_bandwidthrx takes <topic> <bytes_per_s> <queue> <nodes>",
    fp_limit_bandwidth_install, FP_AT_SUBSCRIBERS},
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
  fp_rx_removed,
  fp_delay_responses_removed,
};

void fp_fault_removed(const struct fp_fault * fault)
{
  for (size_t i = 0; i < sizeof removed_hooks / sizeof removed_hooks[0]; ++i) {
    removed_hooks[i](fault);
  }
}
