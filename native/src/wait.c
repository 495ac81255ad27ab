/* rmw_wait: wakes a node for the messages held at its subscriptions (fp_received.h).
 * Before the middleware's wait its timeout is shortened to the first of them to fall
 * due (to no wait when one is ready); after it, a subscription with a message ready is
 * kept in the wait set (the middleware set it to NULL: nothing new arrived), so the
 * executor takes it, and the wait counts as woken rather than timed out. */
#include <stdlib.h>
#include <string.h>

#include "fp_forward.h"
#include "fp_received.h"

#define FP_EXPORT __attribute__((visibility("default")))
#define ON_STACK 64

FP_EXPORT rmw_ret_t rmw_wait(
  rmw_subscriptions_t * subscriptions, rmw_guard_conditions_t * guard_conditions,
  rmw_services_t * services, rmw_clients_t * clients, rmw_events_t * events,
  rmw_wait_set_t * wait_set, const rmw_time_t * wait_timeout)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  size_t count = subscriptions != NULL ? subscriptions->subscriber_count : 0;
  if (count == 0 || !fp_rx_holding()) {
    return fp_real.rmw_wait(subscriptions, guard_conditions, services, clients, events,
             wait_set, wait_timeout);
  }
  void * stack[ON_STACK];
  void ** asked = count <= ON_STACK ? stack : malloc(count * sizeof *asked);
  if (asked == NULL) {  /* no memory: the wait as it is (held messages wait for traffic) */
    return fp_real.rmw_wait(subscriptions, guard_conditions, services, clients, events,
             wait_set, wait_timeout);
  }
  memcpy(asked, subscriptions->subscribers, count * sizeof *asked);
  int64_t until = fp_rx_wait_plan(asked, count);
  rmw_time_t shortened;
  const rmw_time_t * timeout = wait_timeout;
  if (until >= 0 && (timeout == NULL ||
    (uint64_t)until < timeout->sec * 1000000000ULL + timeout->nsec))
  {
    shortened.sec = (uint64_t)until / 1000000000ULL;
    shortened.nsec = (uint64_t)until % 1000000000ULL;
    timeout = &shortened;
  }
  rmw_ret_t ret = fp_real.rmw_wait(subscriptions, guard_conditions, services, clients, events,
      wait_set, timeout);
  int woken = 0;
  if (ret == RMW_RET_OK || ret == RMW_RET_TIMEOUT) {
    for (size_t i = 0; i < count; ++i) {
      if (asked[i] != NULL && subscriptions->subscribers[i] == NULL && fp_rx_ready(asked[i])) {
        subscriptions->subscribers[i] = asked[i];
        woken = 1;
      }
    }
  }
  if (asked != stack) {
    free(asked);
  }
  return ret == RMW_RET_TIMEOUT && woken ? RMW_RET_OK : ret;
}
