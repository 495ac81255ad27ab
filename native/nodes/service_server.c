/* A C service server on rcl (test_msgs/srv/BasicTypes), for faultplane's native tests:
 * examples/nodes/service_server.py's "basic" server in C.
 *
 *   service_server NODE SERVICE OUT
 *
 * Answers each request with its int32_value and string_value "<SERVICE>:<n>" (n: the
 * request's int32_value), and appends "<SERVICE> <n> <time ns>" to OUT for every request
 * its callback sees. Runs until killed. */
#include "basic_types_service.h"
#include "rcl_node.h"

static void record(const char * name, int value, FILE * out)
{
  fprintf(out, "%s %d %lld\n", name, value, c_node_wall_ns());
}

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
  rcl_service_t service;
  rcl_wait_set_t wait_set;
  if (c_node_start(&cn, "service_server", argc, argv, argv[1]) != 0 ||
    c_node_service(&cn, &service, ROSIDL_GET_SRV_TYPE_SUPPORT(test_msgs, srv, BasicTypes),
    argv[2], &wait_set) != 0)
  {
    return 1;
  }
  test_msgs__srv__BasicTypes_Request request;
  test_msgs__srv__BasicTypes_Response response;
  basic_types_init(&request, &response);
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
    if (basic_types_answer(&cn, &service, argv[2], &request, &response, record, out) != 0) {
      return 1;
    }
  }
}
