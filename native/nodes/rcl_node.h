/* What the C service nodes share: rcl and one node started, and rcl's error said. */
#ifndef FP_TEST_RCL_NODE_H_
#define FP_TEST_RCL_NODE_H_

#include <stdio.h>
#include <time.h>

#include <rcl/rcl.h>
#include <rcutils/error_handling.h>

/* Says what failed and rcl's error on stderr; 1, the nodes' exit status. */
static inline int rcl_node_fail(const char * program, const char * what)
{
  fprintf(stderr, "%s: %s: %s\n", program, what, rcutils_get_error_string().str);
  return 1;
}

/* rcl initialised in context and node named name created: 0, or rcl_node_fail's 1. */
static inline int rcl_node_start(const char * program, int argc, char ** argv,
  const char * name, rcl_context_t * context, rcl_node_t * node)
{
  rcl_init_options_t options = rcl_get_zero_initialized_init_options();
  if (rcl_init_options_init(&options, rcl_get_default_allocator()) != RCL_RET_OK) {
    return rcl_node_fail(program, "rcl_init_options_init");
  }
  *context = rcl_get_zero_initialized_context();
  if (rcl_init(argc, (const char * const *)argv, &options, context) != RCL_RET_OK) {
    return rcl_node_fail(program, "rcl_init");
  }
  *node = rcl_get_zero_initialized_node();
  rcl_node_options_t node_options = rcl_node_get_default_options();
  if (rcl_node_init(node, name, "", context, &node_options) != RCL_RET_OK) {
    return rcl_node_fail(program, "rcl_node_init");
  }
  return 0;
}

/* Wall-clock nanoseconds (what the test nodes write), and monotonic milliseconds. */
static inline long long rcl_node_wall_ns(void)
{
  struct timespec now;
  clock_gettime(CLOCK_REALTIME, &now);
  return (long long)now.tv_sec * 1000000000LL + now.tv_nsec;
}

static inline double rcl_node_monotonic_ms(void)
{
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (double)now.tv_sec * 1e3 + (double)now.tv_nsec / 1e6;
}

#endif  /* FP_TEST_RCL_NODE_H_ */
