/* The take path: a message a fault drops at this process's subscriptions (the subscriber
 * placement: some publisher of the topic has no agent) is taken from the middleware and
 * discarded, and the next one is taken in its place; with none left, "nothing taken"
 * (what rcl reports as a failed take, which executors skip). A sequence is compacted in
 * place, the dropped messages' storage moved behind the kept ones. */
#include <string.h>

#include "fp_forward.h"
#include "fp_received.h"
#include "fp_shim.h"

#define FP_EXPORT __attribute__((visibility("default")))

/* Takes with info until a message survives the faults, or none is left; the kept one
 * gets the field edits at the subscriber (message typed, or serialized; NULL: neither).
 * A message the holding kinds at the subscriber are given (fp_rx_admit) is handed out
 * when it leaves them, first in line (fp_rx_serve), before anything newer is taken. */
#define TAKE_UNTIL_KEPT(call, message, serialized) \
  do { \
    for (;;) { \
      int served = fp_rx_serve(subscription, (message), (serialized), info); \
      if (served != 0) { \
        *taken = served > 0; \
        return served > 0 ? RMW_RET_OK : RMW_RET_ERROR; \
      } \
      rmw_ret_t ret = (call); \
      if (ret != RMW_RET_OK || !*taken) { \
        return ret; \
      } \
      if (!fp_intercept_take(subscription, info)) { \
        fp_intercept_taken(subscription, (message), (serialized), info); \
        if (fp_rx_admit(subscription, (message), (serialized), info) == FP_PASS) { \
          return ret; \
        } \
      } \
      *taken = false; \
    } \
  } while (0)

FP_EXPORT rmw_ret_t rmw_take_with_info(
  const rmw_subscription_t * subscription, void * ros_message, bool * taken,
  rmw_message_info_t * message_info, rmw_subscription_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  rmw_message_info_t * info = message_info;
  TAKE_UNTIL_KEPT(fp_real.rmw_take_with_info(subscription, ros_message, taken, info,
    allocation), ros_message, NULL);
}

FP_EXPORT rmw_ret_t rmw_take(
  const rmw_subscription_t * subscription, void * ros_message, bool * taken,
  rmw_subscription_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  rmw_message_info_t local = rmw_get_zero_initialized_message_info();
  rmw_message_info_t * info = &local;
  TAKE_UNTIL_KEPT(fp_real.rmw_take_with_info(subscription, ros_message, taken, info,
    allocation), ros_message, NULL);
}

FP_EXPORT rmw_ret_t rmw_take_serialized_message_with_info(
  const rmw_subscription_t * subscription, rmw_serialized_message_t * serialized_message,
  bool * taken, rmw_message_info_t * message_info, rmw_subscription_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  rmw_message_info_t * info = message_info;
  TAKE_UNTIL_KEPT(fp_real.rmw_take_serialized_message_with_info(subscription,
    serialized_message, taken, info, allocation), NULL, serialized_message);
}

FP_EXPORT rmw_ret_t rmw_take_serialized_message(
  const rmw_subscription_t * subscription, rmw_serialized_message_t * serialized_message,
  bool * taken, rmw_subscription_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  rmw_message_info_t local = rmw_get_zero_initialized_message_info();
  rmw_message_info_t * info = &local;
  TAKE_UNTIL_KEPT(fp_real.rmw_take_serialized_message_with_info(subscription,
    serialized_message, taken, info, allocation), NULL, serialized_message);
}

FP_EXPORT rmw_ret_t rmw_take_dynamic_message_with_info(
  const rmw_subscription_t * subscription,
  rosidl_dynamic_typesupport_dynamic_data_t * dynamic_message, bool * taken,
  rmw_message_info_t * message_info, rmw_subscription_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  rmw_message_info_t * info = message_info;
  TAKE_UNTIL_KEPT(fp_real.rmw_take_dynamic_message_with_info(subscription, dynamic_message,
    taken, info, allocation), NULL, NULL);
}

FP_EXPORT rmw_ret_t rmw_take_dynamic_message(
  const rmw_subscription_t * subscription,
  rosidl_dynamic_typesupport_dynamic_data_t * dynamic_message, bool * taken,
  rmw_subscription_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  rmw_message_info_t local = rmw_get_zero_initialized_message_info();
  rmw_message_info_t * info = &local;
  TAKE_UNTIL_KEPT(fp_real.rmw_take_dynamic_message_with_info(subscription, dynamic_message,
    taken, info, allocation), NULL, NULL);
}

FP_EXPORT rmw_ret_t rmw_take_sequence(
  const rmw_subscription_t * subscription, size_t count, rmw_message_sequence_t * message_sequence,
  rmw_message_info_sequence_t * message_info_sequence, size_t * taken,
  rmw_subscription_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  if (fp_rx_holding() || fp_active_faults() > 0) {
    /* One at a time, through the holding kinds at the subscriber (and what they hold
     * first), so a sequence gets what single takes would. */
    *taken = 0;
    for (size_t i = 0; i < count && i < message_sequence->capacity &&
      i < message_info_sequence->capacity; ++i)
    {
      bool one = false;
      rmw_ret_t ret = rmw_take_with_info(subscription, message_sequence->data[i], &one,
          &message_info_sequence->data[i], allocation);
      if (ret != RMW_RET_OK) {
        return ret;
      }
      if (!one) {
        break;
      }
      *taken += 1;
    }
    message_sequence->size = *taken;
    message_info_sequence->size = *taken;
    return RMW_RET_OK;
  }
  rmw_ret_t ret = fp_real.rmw_take_sequence(subscription, count, message_sequence,
      message_info_sequence, taken, allocation);
  if (ret != RMW_RET_OK) {
    return ret;
  }
  size_t kept = 0;
  for (size_t i = 0; i < *taken; ++i) {
    if (fp_intercept_take(subscription, &message_info_sequence->data[i])) {
      continue;
    }
    if (kept != i) {  /* swap: the dropped message's storage stays in the sequence */
      void * message = message_sequence->data[kept];
      message_sequence->data[kept] = message_sequence->data[i];
      message_sequence->data[i] = message;
      rmw_message_info_t info = message_info_sequence->data[kept];
      message_info_sequence->data[kept] = message_info_sequence->data[i];
      message_info_sequence->data[i] = info;
    }
    fp_intercept_taken(subscription, message_sequence->data[kept], NULL,
      &message_info_sequence->data[kept]);
    ++kept;
  }
  *taken = kept;
  message_sequence->size = kept;
  message_info_sequence->size = kept;
  return RMW_RET_OK;
}
