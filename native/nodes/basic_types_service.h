/* The test_msgs/srv/BasicTypes server's part the C service nodes share (service_server.c,
 * talking_server.c; service_client.c its zeroed messages): examples/nodes/service_server.py's
 * "basic" answer. Header only, as rcl_node.h. */
#ifndef FAULTPLANE_BASIC_TYPES_SERVICE_H_
#define FAULTPLANE_BASIC_TYPES_SERVICE_H_

#include <string.h>

#include <rosidl_runtime_c/string_functions.h>
#include <test_msgs/srv/basic_types.h>

#include "rcl_node.h"

/* A request and a response, zeroed first: rosidl's init sets only the fields with
 * defaults (Python zeroes all). */
static inline void basic_types_init(test_msgs__srv__BasicTypes_Request * request,
  test_msgs__srv__BasicTypes_Response * response)
{
  memset(request, 0, sizeof *request);
  memset(response, 0, sizeof *response);
  test_msgs__srv__BasicTypes_Request__init(request);
  test_msgs__srv__BasicTypes_Response__init(response);
}

/* Answers every request service holds now with its int32_value and string_value
 * "<name>:<n>" (n: the request's int32_value), each first handed to on_request (NULL:
 * none) with out; 1 once rcl failed (said on stderr). */
static inline int basic_types_answer(struct c_node * n, rcl_service_t * service,
  const char * name, test_msgs__srv__BasicTypes_Request * request,
  test_msgs__srv__BasicTypes_Response * response,
  void (*on_request)(const char * name, int value, FILE * out), FILE * out)
{
  char text[300];
  rmw_request_id_t header;
  while (rcl_take_request(service, &header, request) == RCL_RET_OK) {
    if (on_request != NULL) {
      on_request(name, (int)request->int32_value, out);
    }
    response->int32_value = request->int32_value;
    snprintf(text, sizeof text, "%s:%d", name, (int)request->int32_value);
    rosidl_runtime_c__String__assign(&response->string_value, text);
    if (rcl_send_response(service, &header, response) != RCL_RET_OK) {
      return c_node_fail(n, "rcl_send_response");
    }
  }
  return 0;
}

#endif  /* FAULTPLANE_BASIC_TYPES_SERVICE_H_ */
