/* Times rcl_publish of a small std_msgs/String in a C process, for bench_native.py.
 *
 *   native_publish_probe NODE TOPIC BLOCKS BLOCK_SIZE [START_FILE]
 *
 * Waits for START_FILE (if given), then publishes BLOCKS blocks of BLOCK_SIZE messages
 * back to back and prints one JSON line: {"ns_per_publish": [one median-free figure per
 * block]}. The topic has no subscriber: what is timed is rcl, the rmw layer and the
 * middleware's write, not the network. */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <unistd.h>

#include <rcl/rcl.h>
#include <rcutils/error_handling.h>
#include <rosidl_runtime_c/string_functions.h>
#include <std_msgs/msg/string.h>

static double now_ns(void)
{
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

int main(int argc, char ** argv)
{
  if (argc != 5 && argc != 6) {
    fprintf(stderr, "usage: native_publish_probe NODE TOPIC BLOCKS BLOCK_SIZE [START_FILE]\n");
    return 2;
  }
  long blocks = strtol(argv[3], NULL, 10), size = strtol(argv[4], NULL, 10);
  rcl_init_options_t options = rcl_get_zero_initialized_init_options();
  rcl_context_t context = rcl_get_zero_initialized_context();
  rcl_node_t node = rcl_get_zero_initialized_node();
  rcl_node_options_t node_options = rcl_node_get_default_options();
  rcl_publisher_t publisher = rcl_get_zero_initialized_publisher();
  rcl_publisher_options_t publisher_options = rcl_publisher_get_default_options();
  if (rcl_init_options_init(&options, rcl_get_default_allocator()) != RCL_RET_OK ||
    rcl_init(argc, (const char * const *)argv, &options, &context) != RCL_RET_OK ||
    rcl_node_init(&node, argv[1], "", &context, &node_options) != RCL_RET_OK ||
    rcl_publisher_init(&publisher, &node, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
    argv[2], &publisher_options) != RCL_RET_OK)
  {
    fprintf(stderr, "native_publish_probe: %s\n", rcutils_get_error_string().str);
    return 1;
  }
  struct timespec poll = {0, 10000000L};
  while (argc == 6 && access(argv[5], F_OK) != 0) {
    nanosleep(&poll, NULL);
  }
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  rosidl_runtime_c__String__assign(&msg.data, "hello");
  printf("{\"ns_per_publish\": [");
  for (long b = 0; b < blocks; ++b) {
    double start = now_ns();
    for (long i = 0; i < size; ++i) {
      if (rcl_publish(&publisher, &msg, NULL) != RCL_RET_OK) {
        fprintf(stderr, "native_publish_probe: %s\n", rcutils_get_error_string().str);
        return 1;
      }
    }
    printf("%s%.1f", b ? ", " : "", (now_ns() - start) / (double)size);
  }
  printf("]}\n");
  std_msgs__msg__String__fini(&msg);
  return 0;
}
