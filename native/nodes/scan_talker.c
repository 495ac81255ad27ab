/* A C publisher of sensor_msgs/LaserScan on rcl, for faultplane's native tests.
 *
 *   scan_talker NODE TOPIC PERIOD_MS [SUBSCRIBERS]
 *
 * Publishes scans forever every PERIOD_MS, once SUBSCRIBERS subscriptions are matched:
 * header.frame_id is the publisher's sequence number ("1", "2", ...), 360 ranges of
 * 0.5 + n / 1000 m each and 360 intensities (the sequences that a delay's serialization
 * must carry whole). */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include <rosidl_runtime_c/primitives_sequence_functions.h>
#include <rosidl_runtime_c/string_functions.h>
#include <sensor_msgs/msg/laser_scan.h>

#include "rcl_node.h"

#define BEAMS 360

int main(int argc, char ** argv)
{
  if (argc != 4 && argc != 5) {
    fprintf(stderr, "usage: scan_talker NODE TOPIC PERIOD_MS [SUBSCRIBERS]\n");
    return 2;
  }
  long period_ms = strtol(argv[3], NULL, 10);
  size_t subscribers = argc == 5 ? (size_t)strtoul(argv[4], NULL, 10) : 0;
  struct c_node n;
  rcl_publisher_t publisher;
  if (c_node_start(&n, "scan_talker", argc, argv, argv[1]) != 0 ||
    c_node_publisher(&n, &publisher, ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, LaserScan),
    argv[2]) != 0 || c_node_wait_for_subscribers(&n, &publisher, subscribers) != 0)
  {
    return 1;
  }
  sensor_msgs__msg__LaserScan scan;
  sensor_msgs__msg__LaserScan__init(&scan);
  if (!rosidl_runtime_c__float__Sequence__init(&scan.ranges, BEAMS) ||
    !rosidl_runtime_c__float__Sequence__init(&scan.intensities, BEAMS))
  {
    return c_node_fail(&n, "sequence init");
  }
  scan.angle_min = -3.14159f;
  scan.angle_max = 3.14159f;
  scan.angle_increment = 6.28318f / BEAMS;
  scan.range_min = 0.1f;
  scan.range_max = 30.0f;
  struct timespec period = {period_ms / 1000, (period_ms % 1000) * 1000000L};
  char frame[32];
  for (long i = 1;; ++i) {
    snprintf(frame, sizeof frame, "%ld", i);
    rosidl_runtime_c__String__assign(&scan.header.frame_id, frame);
    for (size_t b = 0; b < BEAMS; ++b) {
      scan.ranges.data[b] = 0.5f + (float)i / 1000.0f;
      scan.intensities.data[b] = (float)b;
    }
    if (rcl_publish(&publisher, &scan, NULL) != RCL_RET_OK) {
      return c_node_fail(&n, "rcl_publish");
    }
    nanosleep(&period, NULL);
  }
}
