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

#include <rcl/rcl.h>
#include <rcutils/error_handling.h>
#include <rosidl_runtime_c/primitives_sequence_functions.h>
#include <rosidl_runtime_c/string_functions.h>
#include <sensor_msgs/msg/laser_scan.h>

#define BEAMS 360

static int fail(const char * what)
{
  fprintf(stderr, "scan_talker: %s: %s\n", what, rcutils_get_error_string().str);
  return 1;
}

int main(int argc, char ** argv)
{
  if (argc != 4 && argc != 5) {
    fprintf(stderr, "usage: scan_talker NODE TOPIC PERIOD_MS [SUBSCRIBERS]\n");
    return 2;
  }
  long period_ms = strtol(argv[3], NULL, 10);
  size_t subscribers = argc == 5 ? (size_t)strtoul(argv[4], NULL, 10) : 0;
  rcl_init_options_t options = rcl_get_zero_initialized_init_options();
  rcl_context_t context = rcl_get_zero_initialized_context();
  rcl_node_t node = rcl_get_zero_initialized_node();
  rcl_node_options_t node_options = rcl_node_get_default_options();
  rcl_publisher_t publisher = rcl_get_zero_initialized_publisher();
  rcl_publisher_options_t publisher_options = rcl_publisher_get_default_options();
  publisher_options.qos.depth = 1000;
  if (rcl_init_options_init(&options, rcl_get_default_allocator()) != RCL_RET_OK) {
    return fail("rcl_init_options_init");
  }
  if (rcl_init(argc, (const char * const *)argv, &options, &context) != RCL_RET_OK ||
    rcl_node_init(&node, argv[1], "", &context, &node_options) != RCL_RET_OK ||
    rcl_publisher_init(&publisher, &node,
    ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, LaserScan), argv[2],
    &publisher_options) != RCL_RET_OK)
  {
    return fail("rcl init");
  }
  struct timespec poll = {0, 10000000L};
  for (size_t matched = 0; matched < subscribers; nanosleep(&poll, NULL)) {
    if (rcl_publisher_get_subscription_count(&publisher, &matched) != RCL_RET_OK) {
      return fail("rcl_publisher_get_subscription_count");
    }
  }
  if (subscribers > 0) {
    struct timespec settle = {0, 300000000L};  /* the reader matches this writer too */
    nanosleep(&settle, NULL);
  }
  sensor_msgs__msg__LaserScan scan;
  sensor_msgs__msg__LaserScan__init(&scan);
  if (!rosidl_runtime_c__float__Sequence__init(&scan.ranges, BEAMS) ||
    !rosidl_runtime_c__float__Sequence__init(&scan.intensities, BEAMS))
  {
    return fail("sequence init");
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
      return fail("rcl_publish");
    }
    nanosleep(&period, NULL);
  }
}
