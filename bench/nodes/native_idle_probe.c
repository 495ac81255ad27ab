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
 * shim does on an idle publish. Each pair has a third block, the delegate again (an A/A
 * control: its difference to the delegate block is the measurement's own noise and any
 * bias of a block's place), in the orders S D D' and D' D S alternately. The timing
 * thread is pinned to the CPU it starts on (the middleware's threads are not), so a
 * block is not moved between the cores mid-way. Prints one JSON line {"shim_ns": [...],
 * "delegate_ns": [...], "control_ns": [...], "cpu": N}, ns per publish per block. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <pthread.h>
#include <sched.h>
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
  int cpu = sched_getcpu();
  cpu_set_t one;
  CPU_ZERO(&one);
  CPU_SET(cpu, &one);
  if (cpu < 0 || pthread_setaffinity_np(pthread_self(), sizeof one, &one) != 0) {
    cpu = -1;  /* unpinned: the figures stand, a little noisier */
  }
  block_ns(through_shim, handle, &msg, size);  /* warm both paths up */
  block_ns(straight, handle, &msg, size);
  double * shim_ns = calloc((size_t)pairs, sizeof *shim_ns);
  double * delegate_ns = calloc((size_t)pairs, sizeof *delegate_ns);
  double * control_ns = calloc((size_t)pairs, sizeof *control_ns);
  if (shim_ns == NULL || delegate_ns == NULL || control_ns == NULL) {
    return c_node_fail(&n, "calloc");
  }
  for (long p = 0; p < pairs; ++p) {
    double * first = p % 2 == 0 ? &shim_ns[p] : &control_ns[p];
    double * last = p % 2 == 0 ? &control_ns[p] : &shim_ns[p];
    *first = block_ns(first == &shim_ns[p] ? through_shim : straight, handle, &msg, size);
    delegate_ns[p] = block_ns(straight, handle, &msg, size);
    *last = block_ns(last == &shim_ns[p] ? through_shim : straight, handle, &msg, size);
    if (shim_ns[p] < 0 || delegate_ns[p] < 0 || control_ns[p] < 0) {
      return c_node_fail(&n, "rmw_publish");
    }
  }
  const char * names[] = {"shim_ns", "delegate_ns", "control_ns"};
  double * columns[] = {shim_ns, delegate_ns, control_ns};
  printf("{");
  for (int c = 0; c < 3; ++c) {
    printf("\"%s\": [", names[c]);
    for (long p = 0; p < pairs; ++p) {
      printf("%s%.2f", p ? ", " : "", columns[c][p]);
    }
    printf("], ");
    free(columns[c]);
  }
  printf("\"cpu\": %d}\n", cpu);
  std_msgs__msg__String__fini(&msg);
  return 0;
}
