/* A C publisher on rcl (std_msgs/String), for faultplane's native tests.
 *
 *   talker NODE TOPIC COUNT PERIOD_MS [SUBSCRIBERS [stamp]]
 *
 * Publishes "1" .. "COUNT" (COUNT 0: forever; the data is the publisher's sequence number,
 * as examples/nodes/talker.py's) every PERIOD_MS, once SUBSCRIBERS subscriptions (0 by
 * default) are matched; with "stamp", "<n>:<publish time ns>" (examples/nodes/talker.py's
 * --stamp). Exits 1 with rcl's error on stderr if rcl cannot start. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <rcl/rcl.h>
#include <rcutils/error_handling.h>
#include <std_msgs/msg/string.h>
#include <rosidl_runtime_c/string_functions.h>

static int fail(const char * what)
{
  fprintf(stderr, "talker: %s: %s\n", what, rcutils_get_error_string().str);
  return 1;
}

int main(int argc, char ** argv)
{
  if (argc < 5 || argc > 7) {
    fprintf(stderr, "usage: talker NODE TOPIC COUNT PERIOD_MS [SUBSCRIBERS [stamp]]\n");
    return 2;
  }
  long count = strtol(argv[3], NULL, 10);
  long period_ms = strtol(argv[4], NULL, 10);
  size_t subscribers = argc >= 6 ? (size_t)strtoul(argv[5], NULL, 10) : 0;
  int stamp = argc == 7 && strcmp(argv[6], "stamp") == 0;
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
  rcl_publisher_t publisher = rcl_get_zero_initialized_publisher();
  rcl_publisher_options_t publisher_options = rcl_publisher_get_default_options();
  publisher_options.qos.depth = 1000;  /* as examples/nodes/talker.py */
  if (rcl_publisher_init(&publisher, &node, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
    argv[2], &publisher_options) != RCL_RET_OK)
  {
    return fail("rcl_publisher_init");
  }
  struct timespec poll = {0, 10000000L};
  for (size_t matched = 0; matched < subscribers; nanosleep(&poll, NULL)) {
    if (rcl_publisher_get_subscription_count(&publisher, &matched) != RCL_RET_OK) {
      return fail("rcl_publisher_get_subscription_count");
    }
  }
  if (subscribers > 0) {
    /* This side matched the reader; give the reader the time to match this writer, or it
     * may discard the first messages (volatile durability). */
    struct timespec settle = {0, 300000000L};
    nanosleep(&settle, NULL);
  }
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  char text[64];
  struct timespec period = {period_ms / 1000, (period_ms % 1000) * 1000000L};
  for (long i = 1; count == 0 || i <= count; ++i) {
    if (stamp) {
      struct timespec now;
      clock_gettime(CLOCK_REALTIME, &now);
      snprintf(text, sizeof text, "%ld:%lld", i,
        (long long)now.tv_sec * 1000000000LL + now.tv_nsec);
    } else {
      snprintf(text, sizeof text, "%ld", i);
    }
    rosidl_runtime_c__String__assign(&msg.data, text);
    if (rcl_publish(&publisher, &msg, NULL) != RCL_RET_OK) {
      return fail("rcl_publish");
    }
    nanosleep(&period, NULL);
  }
  std_msgs__msg__String__fini(&msg);
  int failed = rcl_publisher_fini(&publisher, &node) != RCL_RET_OK;
  failed |= rcl_node_fini(&node) != RCL_RET_OK;
  failed |= rcl_shutdown(&context) != RCL_RET_OK;
  return failed;
}
