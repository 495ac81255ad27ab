/* See fp_serialized.h. */
#include "fp_serialized.h"

#include <string.h>

#include <rcutils/allocator.h>
#include <rcutils/error_handling.h>
#include <rmw/serialized_message.h>

#include "fp_forward.h"

void fp_serialized_discard(rmw_serialized_message_t * message)
{
  if (rmw_serialized_message_fini(message) != RMW_RET_OK) {
    rcutils_reset_error();  /* a buffer we allocated: nothing else to do */
  }
}

rmw_ret_t fp_serialized_copy(rmw_serialized_message_t * out,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  *out = rmw_get_zero_initialized_serialized_message();
  rcutils_allocator_t allocator = rcutils_get_default_allocator();
  rmw_ret_t ret = rmw_serialized_message_init(out, 0, &allocator);
  if (ret != RMW_RET_OK) {
    return ret;
  }
  if (serialized != NULL) {
    ret = rmw_serialized_message_resize(out, serialized->buffer_length);
    if (ret == RMW_RET_OK) {
      memcpy(out->buffer, serialized->buffer, serialized->buffer_length);
      out->buffer_length = serialized->buffer_length;
    }
  } else {
    ret = fp_real.rmw_serialize(ros_message, type_support, out);
  }
  if (ret != RMW_RET_OK) {
    fp_serialized_discard(out);
  }
  return ret;
}
