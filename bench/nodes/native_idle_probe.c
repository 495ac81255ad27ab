/* The idle shim's cost per publish, in ONE process on rmw_faultplane, for bench_native.py.
 *
 *   native_idle_probe NODE TOPIC PAIRS BLOCK_SIZE [SUBSCRIBERS]
 *
 * On one publisher (a small std_msgs/String; once SUBSCRIBERS subscriptions, in other
 * processes, are matched: none by default) it times blocks of
 * BLOCK_SIZE rmw_publish calls through the shim (the process's rmw_publish: the
 * preloaded shim's, what rcl_publish calls) and blocks straight to the delegate's own
 * rmw_publish (dlsym in the delegate library, FAULTPLANE_RMW_DELEGATE), alternately
 * (ABBA: pair p is shim then delegate, p + 1 delegate then shim), so drift and the
 * machine's load fall on both alike. Same message, same handle (the shim hands rcl the
 * delegate's own publisher), same middleware write: the difference is everything the
 * shim does on an idle publish. Prints one JSON line {"shim_ns": [...], "delegate_ns":
 * [...]}, ns per publish per block. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <rmw/rmw.h>
#include <rosidl_runtime_c/string_functions.h>
#include <std_msgs/msg/string.h>

#include "../../native/nodes/rcl_node.h"

typedef rmw_ret_t (*publish_fn)(const rmw_publisher_t *, const void *,
  rmw_publisher_allocation_t *);

static double now_ns(void)
{
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

static double block_ns(publish_fn publish, const rmw_publisher_t * publisher,
  const std_msgs__msg__String * msg, long size)
{
  double start = now_ns();
  for (long i = 0; i < size; ++i) {
    if (publish(publisher, msg, NULL) != RMW_RET_OK) {
      return -1.0;
    }
  }
  return (now_ns() - start) / (double)size;
}

int main(int argc, char ** argv)
{
  if (argc != 5 && argc != 6) {
    fprintf(stderr, "usage: native_idle_probe NODE TOPIC PAIRS BLOCK_SIZE [SUBSCRIBERS]\n");
    return 2;
  }
  long pairs = strtol(argv[3], NULL, 10), size = strtol(argv[4], NULL, 10);
  size_t subscribers = argc == 6 ? (size_t)strtoul(argv[5], NULL, 10) : 0;
  struct c_node n;
  rcl_publisher_t publisher;
  if (c_node_start(&n, "native_idle_probe", argc, argv, argv[1]) != 0 ||
    c_node_publisher(&n, &publisher, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
    argv[2]) != 0 || c_node_wait_for_subscribers(&n, &publisher, subscribers) != 0)
  {
    return 1;
  }
  const char * name = getenv("FAULTPLANE_RMW_DELEGATE");
  char library[128];
  snprintf(library, sizeof library, "lib%s.so", name && name[0] ? name : "rmw_fastrtps_cpp");
  void * delegate = dlopen(library, RTLD_NOW | RTLD_NOLOAD);
  publish_fn through_shim = (publish_fn)dlsym(RTLD_DEFAULT, "rmw_publish");
  publish_fn straight = delegate ? (publish_fn)dlsym(delegate, "rmw_publish") : NULL;
  Dl_info where;
  if (straight == NULL || through_shim == NULL || through_shim == straight ||
    dladdr((void *)through_shim, &where) == 0 || strstr(where.dli_fname, "rmw_faultplane") == NULL)
  {
    fprintf(stderr, "native_idle_probe: not on rmw_faultplane over %s\n", library);
    return 1;
  }
  const rmw_publisher_t * handle = rcl_publisher_get_rmw_handle(&publisher);
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  rosidl_runtime_c__String__assign(&msg.data, "hello");
  block_ns(through_shim, handle, &msg, size);  /* warm both paths up */
  block_ns(straight, handle, &msg, size);
  printf("{\"shim_ns\": [");
  double * delegate_ns = calloc((size_t)pairs, sizeof *delegate_ns);
  for (long p = 0; p < pairs && delegate_ns != NULL; ++p) {
    double shim_ns;
    if (p % 2 == 0) {
      shim_ns = block_ns(through_shim, handle, &msg, size);
      delegate_ns[p] = block_ns(straight, handle, &msg, size);
    } else {
      delegate_ns[p] = block_ns(straight, handle, &msg, size);
      shim_ns = block_ns(through_shim, handle, &msg, size);
    }
    if (shim_ns < 0 || delegate_ns[p] < 0) {
      return c_node_fail(&n, "rmw_publish");
    }
    printf("%s%.2f", p ? ", " : "", shim_ns);
  }
  printf("], \"delegate_ns\": [");
  for (long p = 0; p < pairs && delegate_ns != NULL; ++p) {
    printf("%s%.2f", p ? ", " : "", delegate_ns[p]);
  }
  printf("]}\n");
  free(delegate_ns);
  std_msgs__msg__String__fini(&msg);
  return 0;
}
