/* A C subscriber on rcl (sensor_msgs/LaserScan), for faultplane's native tests.
 *
 *   scan_listener NODE TOPIC OUT
 *
 * Appends "<header.frame_id> <range_max> <ranges...>" to OUT for each scan (each float
 * with 9 significant digits: a float32 exactly; flushed at once), until killed. Exits 1
 * with rcl's error on stderr if rcl cannot start. */
#include <stdio.h>
#include <stdlib.h>

#include <sensor_msgs/msg/laser_scan.h>

#include "rcl_node.h"

static void record(const void * message, void * out)
{
  const sensor_msgs__msg__LaserScan * scan = message;
  fprintf(out, "%s %.9g", scan->header.frame_id.data, (double)scan->range_max);
  for (size_t b = 0; b < scan->ranges.size; ++b) {
    fprintf(out, " %.9g", (double)scan->ranges.data[b]);
  }
  fputc('\n', out);
}

int main(int argc, char ** argv)
{
  sensor_msgs__msg__LaserScan scan;
  sensor_msgs__msg__LaserScan__init(&scan);
  return c_node_listen("scan_listener", argc, argv,
           ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, LaserScan), &scan, record);
}
