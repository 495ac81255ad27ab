/* What faultplane's C test nodes share (talker.c, listener.c, scan_talker.c,
 * scan_listener.c, the service nodes, and any new one): rcl started with one node, a
 * publisher or a subscription with the examples' depth, a service (with its wait set) or
 * a client, the wait for matched subscribers, the take
 * loop, a listener's whole life and the record files. Header only: compile_c_node builds each node from its one source file.
 *
 *   struct c_node n;
 *   if (c_node_start(&n, "talker", argc, argv, argv[1]) != 0) return 1;
 *
 * Every function returns 0, or 1 once it said on stderr "<program>: <what>: <rcl's
 * error>" (the node's exit status). */
#ifndef FAULTPLANE_RCL_NODE_H_
#define FAULTPLANE_RCL_NODE_H_

#include <stdio.h>
#include <time.h>

#include <rcl/rcl.h>
#include <rcutils/error_handling.h>

/* The examples' (examples/nodes/talker.py, listener.py) history depth. */
#define C_NODE_DEPTH 1000

struct c_node {
  const char * program;  /* names the node's errors */
  rcl_context_t context;
  rcl_node_t node;
};

static inline int c_node_fail(const struct c_node * n, const char * what)
{
  fprintf(stderr, "%s: %s: %s\n", n->program, what, rcutils_get_error_string().str);
  return 1;
}

/* rcl initialised from argc/argv, and node name in the root namespace. */
static inline int c_node_start(struct c_node * n, const char * program, int argc, char ** argv,
  const char * name)
{
  n->program = program;
  n->context = rcl_get_zero_initialized_context();
  n->node = rcl_get_zero_initialized_node();
  rcl_init_options_t options = rcl_get_zero_initialized_init_options();
  if (rcl_init_options_init(&options, rcl_get_default_allocator()) != RCL_RET_OK) {
    return c_node_fail(n, "rcl_init_options_init");
  }
  if (rcl_init(argc, (const char * const *)argv, &options, &n->context) != RCL_RET_OK) {
    return c_node_fail(n, "rcl_init");
  }
  rcl_node_options_t node_options = rcl_node_get_default_options();
  if (rcl_node_init(&n->node, name, "", &n->context, &node_options) != RCL_RET_OK) {
    return c_node_fail(n, "rcl_node_init");
  }
  return 0;
}

static inline int c_node_publisher(struct c_node * n, rcl_publisher_t * publisher,
  const rosidl_message_type_support_t * type_support, const char * topic)
{
  *publisher = rcl_get_zero_initialized_publisher();
  rcl_publisher_options_t options = rcl_publisher_get_default_options();
  options.qos.depth = C_NODE_DEPTH;
  if (rcl_publisher_init(publisher, &n->node, type_support, topic, &options) != RCL_RET_OK) {
    return c_node_fail(n, "rcl_publisher_init");
  }
  return 0;
}

/* A service's (and a client's) depth, as the Python server's: a batch client sends all
 * its requests at once. */
#define C_NODE_SERVICE_DEPTH 1000

/* A server of name, and wait_set made for it alone (the servers' loops wait on it). */
static inline int c_node_service(struct c_node * n, rcl_service_t * service,
  const rosidl_service_type_support_t * type_support, const char * name,
  rcl_wait_set_t * wait_set)
{
  *service = rcl_get_zero_initialized_service();
  rcl_service_options_t options = rcl_service_get_default_options();
  options.qos.depth = C_NODE_SERVICE_DEPTH;
  if (rcl_service_init(service, &n->node, type_support, name, &options) != RCL_RET_OK) {
    return c_node_fail(n, "rcl_service_init");
  }
  *wait_set = rcl_get_zero_initialized_wait_set();
  if (rcl_wait_set_init(wait_set, 0, 0, 0, 0, 1, 0, &n->context,
    rcl_get_default_allocator()) != RCL_RET_OK)
  {
    return c_node_fail(n, "rcl_wait_set_init");
  }
  return 0;
}

/* A client of name. */
static inline int c_node_client(struct c_node * n, rcl_client_t * client,
  const rosidl_service_type_support_t * type_support, const char * name)
{
  *client = rcl_get_zero_initialized_client();
  rcl_client_options_t options = rcl_client_get_default_options();
  options.qos.depth = C_NODE_SERVICE_DEPTH;
  if (rcl_client_init(client, &n->node, type_support, name, &options) != RCL_RET_OK) {
    return c_node_fail(n, "rcl_client_init");
  }
  return 0;
}

/* Until subscribers subscriptions are matched (none: at once); then a moment for the
 * readers to match this writer too, or they may discard the first messages (volatile
 * durability). */
static inline int c_node_wait_for_subscribers(struct c_node * n, const rcl_publisher_t * publisher,
  size_t subscribers)
{
  struct timespec poll = {0, 10000000L};
  for (size_t matched = 0; matched < subscribers; nanosleep(&poll, NULL)) {
    if (rcl_publisher_get_subscription_count(publisher, &matched) != RCL_RET_OK) {
      return c_node_fail(n, "rcl_publisher_get_subscription_count");
    }
  }
  if (subscribers > 0) {
    struct timespec settle = {0, 300000000L};
    nanosleep(&settle, NULL);
  }
  return 0;
}

static inline int c_node_subscription(struct c_node * n, rcl_subscription_t * subscription,
  const rosidl_message_type_support_t * type_support, const char * topic)
{
  *subscription = rcl_get_zero_initialized_subscription();
  rcl_subscription_options_t options = rcl_subscription_get_default_options();
  options.qos.depth = C_NODE_DEPTH;
  if (rcl_subscription_init(subscription, &n->node, type_support, topic, &options) !=
    RCL_RET_OK)
  {
    return c_node_fail(n, "rcl_subscription_init");
  }
  return 0;
}

/* Takes every message of subscription into message (an initialised one of its type) and
 * hands it to on_message, until an error (1): a listener's life. */
static inline int c_node_take_forever(struct c_node * n, rcl_subscription_t * subscription,
  void * message, void (*on_message)(const void * message, void * context), void * context)
{
  rcl_wait_set_t wait_set = rcl_get_zero_initialized_wait_set();
  if (rcl_wait_set_init(&wait_set, 1, 0, 0, 0, 0, 0, &n->context,
    rcl_get_default_allocator()) != RCL_RET_OK)
  {
    return c_node_fail(n, "rcl_wait_set_init");
  }
  for (;;) {
    if (rcl_wait_set_clear(&wait_set) != RCL_RET_OK ||
      rcl_wait_set_add_subscription(&wait_set, subscription, NULL) != RCL_RET_OK)
    {
      return c_node_fail(n, "rcl_wait_set");
    }
    rcl_ret_t ret = rcl_wait(&wait_set, RCL_MS_TO_NS(1000));
    if (ret == RCL_RET_TIMEOUT) {
      continue;
    }
    if (ret != RCL_RET_OK) {
      return c_node_fail(n, "rcl_wait");
    }
    rmw_message_info_t info;
    while (rcl_take(subscription, message, &info, NULL) == RCL_RET_OK) {
      on_message(message, context);
    }
  }
}

/* path opened for the node's records (mode: fopen's, "a" for lines appended as they come,
 * "w" for a file written whole at the end), line-buffered with room for a line of 64 KiB:
 * each record line reaches the file whole once written (tests read it while the node
 * runs); NULL once perror said why. */
static inline FILE * c_node_open_record(const char * path, const char * mode)
{
  FILE * out = fopen(path, mode);
  if (out == NULL) {
    perror(path);
    return NULL;
  }
  setvbuf(out, NULL, _IOLBF, 1 << 16);
  return out;
}

/* A listener's life (argv: PROGRAM NODE TOPIC OUT): OUT opened for its records, node NODE
 * subscribed to TOPIC, every message taken into message (initialised, of type_support's
 * type) and handed to on_message with OUT, until an error. 2 for a bad usage or OUT, 1
 * for rcl's errors. */
static inline int c_node_listen(const char * program, int argc, char ** argv,
  const rosidl_message_type_support_t * type_support, void * message,
  void (*on_message)(const void * message, void * out))
{
  if (argc != 4) {
    fprintf(stderr, "usage: %s NODE TOPIC OUT\n", program);
    return 2;
  }
  FILE * out = c_node_open_record(argv[3], "a");
  if (out == NULL) {
    return 2;
  }
  struct c_node n;
  rcl_subscription_t subscription;
  if (c_node_start(&n, program, argc, argv, argv[1]) != 0 ||
    c_node_subscription(&n, &subscription, type_support, argv[2]) != 0)
  {
    return 1;
  }
  return c_node_take_forever(&n, &subscription, message, on_message, out);
}

/* The wall clock in ns (what the records' timestamps are) and a monotonic clock in ms. */
static inline long long c_node_wall_ns(void)
{
  struct timespec now;
  clock_gettime(CLOCK_REALTIME, &now);
  return (long long)now.tv_sec * 1000000000LL + now.tv_nsec;
}

static inline double c_node_monotonic_ms(void)
{
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (double)now.tv_sec * 1e3 + (double)now.tv_nsec / 1e6;
}

/* The node and rcl shut down (after the node's own publishers and subscriptions). */
static inline int c_node_stop(struct c_node * n)
{
  int failed = rcl_node_fini(&n->node) != RCL_RET_OK;
  failed |= rcl_shutdown(&n->context) != RCL_RET_OK;
  return failed ? c_node_fail(n, "rcl shutdown") : 0;
}

#endif  /* FAULTPLANE_RCL_NODE_H_ */
