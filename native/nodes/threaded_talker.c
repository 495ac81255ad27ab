/* A C publisher on rcl whose threads publish on ONE publisher at once, for the test of
 * the shim's numbering under concurrent publishes.
 *
 *   threaded_talker NODE TOPIC THREADS COUNT GO_FILE DONE_FILE
 *
 * Once GO_FILE exists (the test's fault is in force), THREADS threads publish COUNT
 * std_msgs/String each, as fast as they can, on the node's one publisher; then DONE_FILE
 * is created and the node stays up (its agent answers counters) until it is stopped. */
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <unistd.h>

#include <std_msgs/msg/string.h>
#include <rosidl_runtime_c/string_functions.h>

#include "rcl_node.h"

#define MAX_THREADS 16

static rcl_publisher_t publisher;
static long count;
static pthread_barrier_t start_together;

static void * publish_count(void * failed)
{
  std_msgs__msg__String msg;
  std_msgs__msg__String__init(&msg);
  rosidl_runtime_c__String__assign(&msg.data, "x");
  pthread_barrier_wait(&start_together);
  for (long i = 0; i < count; ++i) {
    if (rcl_publish(&publisher, &msg, NULL) != RCL_RET_OK) {
      *(int *)failed = 1;
      break;
    }
  }
  std_msgs__msg__String__fini(&msg);
  return NULL;
}

int main(int argc, char ** argv)
{
  if (argc != 7) {
    fprintf(stderr, "usage: threaded_talker NODE TOPIC THREADS COUNT GO_FILE DONE_FILE\n");
    return 2;
  }
  long threads = strtol(argv[3], NULL, 10);
  count = strtol(argv[4], NULL, 10);
  if (threads < 1 || threads > MAX_THREADS || count < 1) {
    fprintf(stderr, "threaded_talker: THREADS in [1, %d] and COUNT >= 1\n", MAX_THREADS);
    return 2;
  }
  struct c_node n;
  if (c_node_start(&n, "threaded_talker", argc, argv, argv[1]) != 0 ||
    c_node_publisher(&n, &publisher, ROSIDL_GET_MSG_TYPE_SUPPORT(std_msgs, msg, String),
    argv[2]) != 0)
  {
    return 1;
  }
  while (access(argv[5], F_OK) != 0) {
    usleep(10000);  /* the test bounds its own wait for DONE_FILE */
  }
  pthread_t workers[MAX_THREADS];
  int failed[MAX_THREADS] = {0};
  pthread_barrier_init(&start_together, NULL, (unsigned)threads);
  for (long t = 0; t < threads; ++t) {
    if (pthread_create(&workers[t], NULL, publish_count, &failed[t]) != 0) {
      fprintf(stderr, "threaded_talker: pthread_create failed\n");
      return 1;
    }
  }
  int any_failed = 0;
  for (long t = 0; t < threads; ++t) {
    pthread_join(workers[t], NULL);
    any_failed |= failed[t];
  }
  if (any_failed) {
    return c_node_fail(&n, "rcl_publish");
  }
  FILE * done = fopen(argv[6], "w");
  if (done == NULL) {
    perror("threaded_talker: DONE_FILE");
    return 1;
  }
  fclose(done);
  for (;;) {
    pause();
  }
}
