/* rmw_faultplane: an rmw layer preloaded in front of the process's rmw implementation.
 *
 * The ROS wheels link rcl straight to librmw_fastrtps_cpp (there is no
 * rmw_implementation to pick a middleware at run time), so the shim is preloaded
 * (LD_PRELOAD): its rmw_* definitions come first in the process's symbol lookup, and each
 * one calls the delegate's own definition, resolved by name in the delegate library
 * (FAULTPLANE_RMW_DELEGATE, default rmw_fastrtps_cpp). The forwarders are generated from
 * the rmw headers (fp_forward.c); this file holds the intercepted ones: publishers and
 * the publish path (faults), subscriptions, and the loan calls (refused, so that every
 * message takes the intercepted path). Nothing runs at load: a process that never calls
 * rmw (a shell, a launcher) is untouched. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <rmw/error_handling.h>

#include "fp_control.h"
#include "fp_forward.h"
#include "fp_shim.h"

#define FP_EXPORT __attribute__((visibility("default")))
#define DEFAULT_DELEGATE "rmw_fastrtps_cpp"

static pthread_once_t delegate_once = PTHREAD_ONCE_INIT;
static char delegate_error[512];
static int delegate_failed;
static atomic_int delegate_loaded;  /* 1 once fp_real is filled (never again 0) */

static int valid_delegate_name(const char * name)
{
  if (name[0] == '\0' || strlen(name) > 100) {
    return 0;
  }
  for (const char * c = name; *c; ++c) {
    if (!((*c >= 'a' && *c <= 'z') || (*c >= 'A' && *c <= 'Z') || (*c >= '0' && *c <= '9') ||
      *c == '_'))
    {
      return 0;
    }
  }
  return 1;
}

static void load_delegate(void)
{
  const char * name = getenv("FAULTPLANE_RMW_DELEGATE");
  if (name == NULL || name[0] == '\0') {
    name = DEFAULT_DELEGATE;
  }
  if (!valid_delegate_name(name)) {
    snprintf(delegate_error, sizeof delegate_error,
      "FAULTPLANE_RMW_DELEGATE=%.100s is not an rmw implementation's name "
      "(letters, digits and _ only, e.g. rmw_fastrtps_cpp)", name);
    delegate_failed = 1;
    return;
  }
  if (strcmp(name, "rmw_faultplane") == 0) {
    snprintf(delegate_error, sizeof delegate_error,
      "FAULTPLANE_RMW_DELEGATE names rmw_faultplane itself: name the middleware it forwards to");
    delegate_failed = 1;
    return;
  }
  char library[128];
  snprintf(library, sizeof library, "lib%s.so", name);
  void * handle = dlopen(library, RTLD_NOW | RTLD_LOCAL);
  if (handle == NULL) {
    const char * why = dlerror();
    snprintf(delegate_error, sizeof delegate_error,
      "cannot load the rmw delegate %s (FAULTPLANE_RMW_DELEGATE): %s", library,
      why ? why : "unknown error");
    delegate_failed = 1;
    return;
  }
  void * slots[FP_DELEGATE_FUNCTIONS];
  for (size_t i = 0; i < FP_DELEGATE_FUNCTIONS; ++i) {
    dlerror();
    slots[i] = dlsym(handle, fp_delegate_names[i]);
    if (slots[i] == NULL) {
      snprintf(delegate_error, sizeof delegate_error,
        "the rmw delegate %s has no %s: not an rmw implementation of this ROS version",
        library, fp_delegate_names[i]);
      delegate_failed = 1;
      return;
    }
  }
  _Static_assert(sizeof(struct fp_delegate) == sizeof slots, "fp_delegate: one pointer per slot");
  memcpy(&fp_real, slots, sizeof slots);
  atomic_store_explicit(&delegate_loaded, 1, memory_order_release);
}

/* The first calls: the delegate loaded once, or its error set (kept out of line, so the
 * loaded check below is inlined into every rmw function of this file). */
static __attribute__((noinline)) int load_delegate_once(void)
{
  pthread_once(&delegate_once, load_delegate);
  if (delegate_failed) {
    static pthread_once_t said_once = PTHREAD_ONCE_INIT;
    pthread_once(&said_once, fp_say_delegate_error);
    RMW_SET_ERROR_MSG(delegate_error);
    return -1;
  }
  return 0;
}

int fp_ensure_delegate(void)
{
  /* Loaded: every call after the first pays one load, not a call to pthread_once (the
   * idle publish's cost, docs/performance.md section 15). Acquire: fp_real is seen whole. */
  if (atomic_load_explicit(&delegate_loaded, memory_order_acquire)) {
    return 0;
  }
  return load_delegate_once();
}

void fp_say_delegate_error(void)
{
  fprintf(stderr, "rmw_faultplane: %s\n", delegate_error);
}

/* ------------------------------------------------------------------ init and nodes */

FP_EXPORT rmw_ret_t rmw_init(const rmw_init_options_t * options, rmw_context_t * context)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  rmw_ret_t ret = fp_real.rmw_init(options, context);
  if (ret == RMW_RET_OK) {
    fp_control_start();
  }
  return ret;
}

FP_EXPORT rmw_node_t * rmw_create_node(rmw_context_t * context, const char * name,
  const char * namespace_)
{
  if (fp_ensure_delegate() != 0) {
    return NULL;
  }
  rmw_node_t * node = fp_real.rmw_create_node(context, name, namespace_);
  if (node != NULL) {
    char full[512];
    fp_node_name(node, full, sizeof full);
    fp_control_node('+', full);
  }
  return node;
}

FP_EXPORT rmw_ret_t rmw_destroy_node(rmw_node_t * node)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  if (node != NULL) {
    char full[512];
    fp_node_name(node, full, sizeof full);
    fp_control_node('-', full);
  }
  return fp_real.rmw_destroy_node(node);
}

/* ------------------------------------------------------------------ publishers */

FP_EXPORT rmw_publisher_t * rmw_create_publisher(
  const rmw_node_t * node, const rosidl_message_type_support_t * type_support,
  const char * topic_name, const rmw_qos_profile_t * qos_profile,
  const rmw_publisher_options_t * publisher_options)
{
  if (fp_ensure_delegate() != 0) {
    return NULL;
  }
  rmw_publisher_t * publisher = fp_real.rmw_create_publisher(
    node, type_support, topic_name, qos_profile, publisher_options);
  if (publisher != NULL) {
    publisher->can_loan_messages = false;  /* loans would bypass rmw_publish */
    fp_publisher_created(publisher, node, type_support);
  }
  return publisher;
}

FP_EXPORT rmw_ret_t rmw_destroy_publisher(rmw_node_t * node, rmw_publisher_t * publisher)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  fp_publisher_destroyed(publisher);
  return fp_real.rmw_destroy_publisher(node, publisher);
}

FP_EXPORT rmw_ret_t rmw_publish(
  const rmw_publisher_t * publisher, const void * ros_message,
  rmw_publisher_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  if (fp_intercept_publish(publisher, ros_message, NULL) == FP_CONSUMED) {
    return RMW_RET_OK;
  }
  return fp_real.rmw_publish(publisher, ros_message, allocation);
}

FP_EXPORT rmw_ret_t rmw_publish_serialized_message(
  const rmw_publisher_t * publisher, const rmw_serialized_message_t * serialized_message,
  rmw_publisher_allocation_t * allocation)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  if (fp_intercept_publish(publisher, NULL, serialized_message) == FP_CONSUMED) {
    return RMW_RET_OK;
  }
  return fp_real.rmw_publish_serialized_message(publisher, serialized_message, allocation);
}

/* ------------------------------------------------------------------ subscriptions */

FP_EXPORT rmw_subscription_t * rmw_create_subscription(
  const rmw_node_t * node, const rosidl_message_type_support_t * type_support,
  const char * topic_name, const rmw_qos_profile_t * qos_policies,
  const rmw_subscription_options_t * subscription_options)
{
  if (fp_ensure_delegate() != 0) {
    return NULL;
  }
  rmw_subscription_t * subscription = fp_real.rmw_create_subscription(
    node, type_support, topic_name, qos_policies, subscription_options);
  if (subscription != NULL) {
    subscription->can_loan_messages = false;  /* loans would bypass rmw_take */
    fp_subscription_created(subscription, node, type_support);
  }
  return subscription;
}

FP_EXPORT rmw_ret_t rmw_destroy_subscription(rmw_node_t * node,
  rmw_subscription_t * subscription)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  fp_subscription_destroyed(subscription);
  return fp_real.rmw_destroy_subscription(node, subscription);
}

/* ------------------------------------------------------------------ loans: refused */

static rmw_ret_t refuse_loan(void)
{
  RMW_SET_ERROR_MSG("rmw_faultplane refuses loaned messages (every message takes the "
    "faulted path)");
  return RMW_RET_UNSUPPORTED;
}

FP_EXPORT rmw_ret_t rmw_borrow_loaned_message(
  const rmw_publisher_t * publisher, const rosidl_message_type_support_t * type_support,
  void ** ros_message)
{
  (void)publisher; (void)type_support; (void)ros_message;
  return refuse_loan();
}

FP_EXPORT rmw_ret_t rmw_return_loaned_message_from_publisher(
  const rmw_publisher_t * publisher, void * loaned_message)
{
  (void)publisher; (void)loaned_message;
  return refuse_loan();
}

FP_EXPORT rmw_ret_t rmw_publish_loaned_message(
  const rmw_publisher_t * publisher, void * ros_message,
  rmw_publisher_allocation_t * allocation)
{
  (void)publisher; (void)ros_message; (void)allocation;
  return refuse_loan();
}

FP_EXPORT rmw_ret_t rmw_take_loaned_message(
  const rmw_subscription_t * subscription, void ** loaned_message, bool * taken,
  rmw_subscription_allocation_t * allocation)
{
  (void)subscription; (void)loaned_message; (void)taken; (void)allocation;
  return refuse_loan();
}

FP_EXPORT rmw_ret_t rmw_take_loaned_message_with_info(
  const rmw_subscription_t * subscription, void ** loaned_message, bool * taken,
  rmw_message_info_t * message_info, rmw_subscription_allocation_t * allocation)
{
  (void)subscription; (void)loaned_message; (void)taken; (void)message_info; (void)allocation;
  return refuse_loan();
}

FP_EXPORT rmw_ret_t rmw_return_loaned_message_from_subscription(
  const rmw_subscription_t * subscription, void * loaned_message)
{
  (void)subscription; (void)loaned_message;
  return refuse_loan();
}
