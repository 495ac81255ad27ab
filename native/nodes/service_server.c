/* A C service server on rcl (test_msgs/srv/BasicTypes), for faultplane's native tests:
 * examples/nodes/service_server.py's "basic" server in C.
 *
 *   service_server NODE SERVICE OUT
 *
 * Answers each request with its int32_value and string_value "<SERVICE>:<n>" (n: the
 * request's int32_value), and appends "<SERVICE> <n> <time ns>" to OUT for every request
 * its callback sees. Runs until killed. */
#include <stdlib.h>
#include <string.h>

#include <rosidl_runtime_c/string_functions.h>
#include <test_msgs/srv/basic_types.h>

#include "rcl_node.h"

int main(int argc, char ** argv)
{
  if (argc != 4) {
    fprintf(stderr, "usage: service_server NODE SERVICE OUT\n");
    return 2;
  }
  FILE * out = c_node_open_record(argv[3], "a");
  if (out == NULL) {
    return 2;
  }
  struct c_node cn;
  if (c_node_start(&cn, "service_server", argc, argv, argv[1]) != 0) {
    return 1;
  }
  rcl_service_t service = rcl_get_zero_initialized_service();
  rcl_service_options_t options = rcl_service_get_default_options();
  options.qos.depth = 1000;  /* as the Python server: a batch client sends all at once */
  if (rcl_service_init(&service, &cn.node, ROSIDL_GET_SRV_TYPE_SUPPORT(test_msgs, srv, BasicTypes),
    argv[2], &options) != RCL_RET_OK)
  {
    return c_node_fail(&cn, "rcl_service_init");
  }
  rcl_wait_set_t wait_set = rcl_get_zero_initialized_wait_set();
  if (rcl_wait_set_init(&wait_set, 0, 0, 0, 0, 1, 0, &cn.context,
    rcl_get_default_allocator()) != RCL_RET_OK)
  {
    return c_node_fail(&cn, "rcl_wait_set_init");
  }
  test_msgs__srv__BasicTypes_Request request;
  test_msgs__srv__BasicTypes_Response response;
  /* zeroed first: rosidl's init sets only the fields with defaults (Python zeroes all) */
  memset(&request, 0, sizeof request);
  memset(&response, 0, sizeof response);
  test_msgs__srv__BasicTypes_Request__init(&request);
  test_msgs__srv__BasicTypes_Response__init(&response);
  char text[300];
  for (;;) {
    if (rcl_wait_set_clear(&wait_set) != RCL_RET_OK ||
      rcl_wait_set_add_service(&wait_set, &service, NULL) != RCL_RET_OK)
    {
      return c_node_fail(&cn, "rcl_wait_set");
    }
    rcl_ret_t ret = rcl_wait(&wait_set, RCL_MS_TO_NS(1000));
    if (ret == RCL_RET_TIMEOUT) {
      continue;
    }
    if (ret != RCL_RET_OK) {
      return c_node_fail(&cn, "rcl_wait");
    }
    rmw_request_id_t header;
    while (rcl_take_request(&service, &header, &request) == RCL_RET_OK) {
      fprintf(out, "%s %d %lld\n", argv[2], (int)request.int32_value, c_node_wall_ns());
      response.int32_value = request.int32_value;
      snprintf(text, sizeof text, "%s:%d", argv[2], (int)request.int32_value);
      rosidl_runtime_c__String__assign(&response.string_value, text);
      if (rcl_send_response(&service, &header, &response) != RCL_RET_OK) {
        return c_node_fail(&cn, "rcl_send_response");
      }
    }
  }
}
