/* A C service client on rcl (test_msgs/srv/BasicTypes), for faultplane's native tests:
 * examples/nodes/service_client.py's batch mode in C.
 *
 *   service_client NODE SERVICE OUT COUNT DEADLINE_MS START_FILE [SERVERS]
 *
 * Waits for a server (and until its graph counts SERVERS servers of SERVICE, 1 by default:
 * with two servers, a client that has matched only one sends its first requests to that
 * one alone), writes OUT.ready; once START_FILE exists sends requests 1..COUNT
 * (int32_value n, the other fields their defaults, as the Python client's) all at once,
 * takes responses until each came or DEADLINE_MS passed, and writes one line per request
 * "<SERVICE> <n> ok <latency ms> <int32_value>|<string_value>" or "<SERVICE> <n> lost",
 * then OUT.done. Then waits to be killed. */
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include <rcl/graph.h>

#include "basic_types_service.h"
#include "rcl_node.h"

#define MAX_REQUESTS 4096

int main(int argc, char ** argv)
{
  if (argc != 7 && argc != 8) {
    fprintf(stderr,
      "usage: service_client NODE SERVICE OUT COUNT DEADLINE_MS START_FILE [SERVERS]\n");
    return 2;
  }
  long servers = argc == 8 ? strtol(argv[7], NULL, 10) : 1;
  long count = strtol(argv[4], NULL, 10);
  double deadline_ms = strtod(argv[5], NULL);
  if (count < 1 || count > MAX_REQUESTS) {
    fprintf(stderr, "service_client: COUNT must be in [1, %d]\n", MAX_REQUESTS);
    return 2;
  }
  if (servers < 1) {
    fprintf(stderr, "service_client: SERVERS must be at least 1\n");
    return 2;
  }
  struct c_node cn;
  if (c_node_start(&cn, "service_client", argc, argv, argv[1]) != 0) {
    return 1;
  }
  rcl_client_t client;
  if (c_node_client(&cn, &client, ROSIDL_GET_SRV_TYPE_SUPPORT(test_msgs, srv, BasicTypes),
    argv[2]) != 0)
  {
    return 1;
  }
  struct timespec poll = {0, 10000000L};
  for (bool available = false; !available; nanosleep(&poll, NULL)) {
    if (rcl_service_server_is_available(&cn.node, &client, &available) != RCL_RET_OK) {
      return c_node_fail(&cn, "rcl_service_server_is_available");
    }
    size_t seen = 0;
    if (available && servers > 1) {
      if (rcl_count_services(&cn.node, argv[2], &seen) != RCL_RET_OK) {
        return c_node_fail(&cn, "rcl_count_services");
      }
      available = seen >= (size_t)servers;
    }
  }
  char path[4096];
  snprintf(path, sizeof path, "%s.ready", argv[3]);
  FILE * ready = fopen(path, "w");
  if (ready != NULL) {
    fclose(ready);
  }
  while (access(argv[6], F_OK) != 0) {
    nanosleep(&poll, NULL);
  }
  static int64_t sequence[MAX_REQUESTS + 1];
  static double sent_at[MAX_REQUESTS + 1], latency[MAX_REQUESTS + 1];
  static char field[MAX_REQUESTS + 1][300];
  test_msgs__srv__BasicTypes_Request request;
  test_msgs__srv__BasicTypes_Response response;
  basic_types_init(&request, &response);
  for (long n = 1; n <= count; ++n) {
    request.int32_value = (int32_t)n;
    sent_at[n] = c_node_monotonic_ms();
    latency[n] = -1.0;
    if (rcl_send_request(&client, &request, &sequence[n]) != RCL_RET_OK) {
      return c_node_fail(&cn, "rcl_send_request");
    }
  }
  rcl_wait_set_t wait_set = rcl_get_zero_initialized_wait_set();
  if (rcl_wait_set_init(&wait_set, 0, 0, 0, 1, 0, 0, &cn.context,
    rcl_get_default_allocator()) != RCL_RET_OK)
  {
    return c_node_fail(&cn, "rcl_wait_set_init");
  }
  double deadline = c_node_monotonic_ms() + deadline_ms;
  long answered = 0;
  while (answered < count && c_node_monotonic_ms() < deadline) {
    if (rcl_wait_set_clear(&wait_set) != RCL_RET_OK ||
      rcl_wait_set_add_client(&wait_set, &client, NULL) != RCL_RET_OK)
    {
      return c_node_fail(&cn, "rcl_wait_set");
    }
    rcl_ret_t ret = rcl_wait(&wait_set, RCL_MS_TO_NS(10));
    if (ret != RCL_RET_OK && ret != RCL_RET_TIMEOUT) {
      return c_node_fail(&cn, "rcl_wait");
    }
    rmw_request_id_t header;
    while (rcl_take_response(&client, &header, &response) == RCL_RET_OK) {
      for (long n = 1; n <= count; ++n) {
        if (sequence[n] == header.sequence_number && latency[n] < 0.0) {
          latency[n] = c_node_monotonic_ms() - sent_at[n];
          snprintf(field[n], sizeof field[n], "%d|%s", (int)response.int32_value,
            response.string_value.data);
          ++answered;
        }
      }
    }
  }
  FILE * out = c_node_open_record(argv[3], "w");
  if (out == NULL) {
    return 2;
  }
  for (long n = 1; n <= count; ++n) {
    if (latency[n] >= 0.0) {
      fprintf(out, "%s %ld ok %.3f %s\n", argv[2], n, latency[n], field[n]);
    } else {
      fprintf(out, "%s %ld lost\n", argv[2], n);
    }
  }
  fclose(out);
  snprintf(path, sizeof path, "%s.done", argv[3]);
  FILE * done = fopen(path, "w");
  if (done != NULL) {
    fclose(done);
  }
  for (;;) {
    pause();
  }
}
