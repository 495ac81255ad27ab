/* A C subscriber on rcl (sensor_msgs/LaserScan), for faultplane's native tests.
 *
 *   scan_listener NODE TOPIC OUT
 *
 * Appends "<header.frame_id> <range_max> <ranges...>" to OUT for each scan (each float
 * with 9 significant digits: a float32 exactly; flushed at once), until killed. Exits 1
 * with rcl's error on stderr if rcl cannot start. */
#include <stdio.h>
#include <stdlib.h>

#include <rcl/rcl.h>
#include <rcutils/error_handling.h>
#include <sensor_msgs/msg/laser_scan.h>

static int fail(const char * what)
{
  fprintf(stderr, "scan_listener: %s: %s\n", what, rcutils_get_error_string().str);
  return 1;
}

int main(int argc, char ** argv)
{
  if (argc != 4) {
    fprintf(stderr, "usage: scan_listener NODE TOPIC OUT\n");
    return 2;
  }
  FILE * out = fopen(argv[3], "a");
  if (out == NULL) {
    perror(argv[3]);
    return 2;
  }
  setvbuf(out, NULL, _IOFBF, 1 << 16);
  rcl_allocator_t allocator = rcl_get_default_allocator();
  rcl_init_options_t options = rcl_get_zero_initialized_init_options();
  if (rcl_init_options_init(&options, allocator) != RCL_RET_OK) {
    return fail("rcl_init_options_init");
  }
  rcl_context_t context = rcl_get_zero_initialized_context();
  if (rcl_init(argc, (const char * const *)argv, &options, &context) != RCL_RET_OK) {
    return fail("rcl_init");
  }
  rcl_node_t node = rcl_get_zero_initialized_node();
  rcl_node_options_t node_options = rcl_node_get_default_options();
  if (rcl_node_init(&node, argv[1], "", &context, &node_options) != RCL_RET_OK) {
    return fail("rcl_node_init");
  }
  rcl_subscription_t subscription = rcl_get_zero_initialized_subscription();
  rcl_subscription_options_t subscription_options = rcl_subscription_get_default_options();
  subscription_options.qos.depth = 1000;
  if (rcl_subscription_init(&subscription, &node,
    ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, LaserScan), argv[2],
    &subscription_options) != RCL_RET_OK)
  {
    return fail("rcl_subscription_init");
  }
  rcl_wait_set_t wait_set = rcl_get_zero_initialized_wait_set();
  if (rcl_wait_set_init(&wait_set, 1, 0, 0, 0, 0, 0, &context, allocator) != RCL_RET_OK) {
    return fail("rcl_wait_set_init");
  }
  sensor_msgs__msg__LaserScan scan;
  sensor_msgs__msg__LaserScan__init(&scan);
  for (;;) {
    if (rcl_wait_set_clear(&wait_set) != RCL_RET_OK ||
      rcl_wait_set_add_subscription(&wait_set, &subscription, NULL) != RCL_RET_OK)
    {
      return fail("rcl_wait_set");
    }
    rcl_ret_t ret = rcl_wait(&wait_set, RCL_MS_TO_NS(1000));
    if (ret == RCL_RET_TIMEOUT) {
      continue;
    }
    if (ret != RCL_RET_OK) {
      return fail("rcl_wait");
    }
    rmw_message_info_t info;
    while (rcl_take(&subscription, &scan, &info, NULL) == RCL_RET_OK) {
      fprintf(out, "%s %.9g", scan.header.frame_id.data, (double)scan.range_max);
      for (size_t b = 0; b < scan.ranges.size; ++b) {
        fprintf(out, " %.9g", (double)scan.ranges.data[b]);
      }
      fputc('\n', out);
      fflush(out);  /* one whole line at a time: the test reads complete scans */
    }
  }
}
