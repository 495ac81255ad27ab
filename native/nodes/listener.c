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

#include <std_msgs/msg/string.h>

#include "rcl_node.h"

static void record(const void * message, void * out)
{
  const std_msgs__msg__String * msg = message;
  fprintf(out, "%s %lld\n", msg->data.data, c_node_wall_ns());
}

int main(int argc, char ** argv)
{
  if (argc != 4) {
    fprintf(stderr, "usage: listener NODE TOPIC OUT\n");
    return 2;
  }
  FILE * out = c_node_open_record(argv[3], "a");
  if (out == NULL) {
    return 2;
  }
  struct c_node n;
  rcl_subscription_t subscription;
  if (c_node_start(&n, "listener", argc, argv, argv[1]) != 0 ||
    c_node_subscription(&n, &subscription, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
    argv[2]) != 0)
  {
    return 1;
  }
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  return c_node_take_forever(&n, &subscription, &msg, record, out);
}
