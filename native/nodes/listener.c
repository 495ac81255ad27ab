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
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  return c_node_listen("listener", argc, argv, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
           &msg, record);
}
