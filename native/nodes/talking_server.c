/* A C node that publishes and serves, for faultplane's native tests: a topic's delay line
 * and a service's held responses in one process.
 *
 *   talking_server NODE TOPIC SERVICE PERIOD_MS
 *
 * Once a subscriber is matched, publishes "1", "2", ... (std_msgs/String, talker.c's
 * data) on TOPIC every PERIOD_MS, and between publishes answers SERVICE
 * (test_msgs/srv/BasicTypes) as service_server.c does, without a call record. Runs until
 * killed. */
#include <stdio.h>
#include <stdlib.h>

#include <rosidl_runtime_c/string_functions.h>
#include <std_msgs/msg/string.h>

#include "basic_types_service.h"
#include "rcl_node.h"

int main(int argc, char ** argv)
{
  if (argc != 5) {
    fprintf(stderr, "usage: talking_server NODE TOPIC SERVICE PERIOD_MS\n");
    return 2;
  }
  double period_ms = strtod(argv[4], NULL);
  struct c_node cn;
  rcl_publisher_t publisher;
  rcl_service_t service;
  rcl_wait_set_t wait_set;
  if (c_node_start(&cn, "talking_server", argc, argv, argv[1]) != 0 ||
    c_node_publisher(&cn, &publisher, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
    argv[2]) != 0 ||
    c_node_service(&cn, &service, ROSIDL_GET_SRV_TYPE_SUPPORT(test_msgs, srv, BasicTypes),
    argv[3], &wait_set) != 0 ||
    c_node_wait_for_subscribers(&cn, &publisher, 1) != 0)
  {
    return 1;
  }
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  test_msgs__srv__BasicTypes_Request request;
  test_msgs__srv__BasicTypes_Response response;
  basic_types_init(&request, &response);
  char text[32];
  double next_publish = c_node_monotonic_ms();
  for (long n = 1;;) {
    double now = c_node_monotonic_ms();
    if (now >= next_publish) {
      snprintf(text, sizeof text, "%ld", n++);
      rosidl_runtime_c__String__assign(&msg.data, text);
      if (rcl_publish(&publisher, &msg, NULL) != RCL_RET_OK) {
        return c_node_fail(&cn, "rcl_publish");
      }
      next_publish += period_ms;
      continue;
    }
    if (rcl_wait_set_clear(&wait_set) != RCL_RET_OK ||
      rcl_wait_set_add_service(&wait_set, &service, NULL) != RCL_RET_OK)
    {
      return c_node_fail(&cn, "rcl_wait_set");
    }
    rcl_ret_t ret = rcl_wait(&wait_set, RCL_MS_TO_NS((int64_t)(next_publish - now) + 1));
    if (ret != RCL_RET_OK && ret != RCL_RET_TIMEOUT) {
      return c_node_fail(&cn, "rcl_wait");
    }
    if (basic_types_answer(&cn, &service, argv[3], &request, &response, NULL, NULL) != 0) {
      return 1;
    }
  }
}
