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

#include <std_msgs/msg/string.h>
#include <rosidl_runtime_c/string_functions.h>

#include "rcl_node.h"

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
  struct c_node n;
  rcl_publisher_t publisher;
  if (c_node_start(&n, "talker", argc, argv, argv[1]) != 0 ||
    c_node_publisher(&n, &publisher, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
    argv[2]) != 0 || c_node_wait_for_subscribers(&n, &publisher, subscribers) != 0)
  {
    return 1;
  }
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  char text[64];
  struct timespec period = {period_ms / 1000, (period_ms % 1000) * 1000000L};
  for (long i = 1; count == 0 || i <= count; ++i) {
    if (stamp) {
      snprintf(text, sizeof text, "%ld:%lld", i, c_node_wall_ns());
    } else {
      snprintf(text, sizeof text, "%ld", i);
    }
    rosidl_runtime_c__String__assign(&msg.data, text);
    if (rcl_publish(&publisher, &msg, NULL) != RCL_RET_OK) {
      return c_node_fail(&n, "rcl_publish");
    }
    nanosleep(&period, NULL);
  }
  std_msgs__msg__String__fini(&msg);
  if (rcl_publisher_fini(&publisher, &n.node) != RCL_RET_OK) {
    return c_node_fail(&n, "rcl_publisher_fini");
  }
  return c_node_stop(&n);
}
