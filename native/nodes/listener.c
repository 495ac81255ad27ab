/* A C subscriber on rcl (std_msgs/String), for faultplane's native tests.
 *
 *   listener NODE TOPIC OUT
 *
 * Appends "<data> <receive time ns>" to OUT for each message (flushed at once: the format
 * of examples/nodes/listener.py, so tests read both alike), until killed. Exits 1 with
 * rcl's error on stderr if rcl cannot start. */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include <rcl/rcl.h>
#include <rcutils/error_handling.h>
#include <std_msgs/msg/string.h>

static int fail(const char * what)
{
  fprintf(stderr, "listener: %s: %s\n", what, rcutils_get_error_string().str);
  return 1;
}

int main(int argc, char ** argv)
{
  if (argc != 4) {
    fprintf(stderr, "usage: listener NODE TOPIC OUT\n");
    return 2;
  }
  FILE * out = fopen(argv[3], "a");
  if (out == NULL) {
    perror(argv[3]);
    return 2;
  }
  setvbuf(out, NULL, _IOLBF, 0);
  rcl_allocator_t allocator = rcl_get_default_allocator();
  rcl_init_options_t options = rcl_get_zero_initialized_init_options();
  if (rcl_init_options_init(&options, allocator) != RCL_RET_OK) {
    return fail("rcl_init_options_init");
  }
  rcl_context_t context = rcl_get_zero_initialized_context();
  if (rcl_init(argc, (const char * const *)argv, &options, &context) != RCL_RET_OK) {
    return fail("rcl_init");
  }
  rcl_node_t node = rcl_get_zero_initialized_node();
  rcl_node_options_t node_options = rcl_node_get_default_options();
  if (rcl_node_init(&node, argv[1], "", &context, &node_options) != RCL_RET_OK) {
    return fail("rcl_node_init");
  }
  rcl_subscription_t subscription = rcl_get_zero_initialized_subscription();
  rcl_subscription_options_t subscription_options = rcl_subscription_get_default_options();
  subscription_options.qos.depth = 1000;  /* as examples/nodes/listener.py */
  if (rcl_subscription_init(&subscription, &node,
    ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String), argv[2],
    &subscription_options) != RCL_RET_OK)
  {
    return fail("rcl_subscription_init");
  }
  rcl_wait_set_t wait_set = rcl_get_zero_initialized_wait_set();
  if (rcl_wait_set_init(&wait_set, 1, 0, 0, 0, 0, 0, &context, allocator) != RCL_RET_OK) {
    return fail("rcl_wait_set_init");
  }
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  for (;;) {
    if (rcl_wait_set_clear(&wait_set) != RCL_RET_OK ||
      rcl_wait_set_add_subscription(&wait_set, &subscription, NULL) != RCL_RET_OK)
    {
      return fail("rcl_wait_set");
    }
    rcl_ret_t ret = rcl_wait(&wait_set, RCL_MS_TO_NS(1000));
    if (ret == RCL_RET_TIMEOUT) {
      continue;
    }
    if (ret != RCL_RET_OK) {
      return fail("rcl_wait");
    }
    rmw_message_info_t info;
    while (rcl_take(&subscription, &msg, &info, NULL) == RCL_RET_OK) {
      struct timespec now;
      clock_gettime(CLOCK_REALTIME, &now);
      fprintf(out, "%s %lld\n", msg.data.data,
        (long long)now.tv_sec * 1000000000LL + now.tv_nsec);
    }
  }
}
