/* What the shim's parts share: the publisher registry and the publish interception. */
#ifndef FP_SHIM_H_
#define FP_SHIM_H_

#include <rmw/rmw.h>
#include <rosidl_runtime_c/type_description/type_description__struct.h>

#define FP_PASS 0
#define FP_CONSUMED 1

void fp_say_delegate_error(void);

/* The publisher registry (publishers.c): every publisher with its stable identity
 * "<node>#<index>" (index: among the node's live publishers on the topic, as the Python
 * agent's registry numbers them) and its publish sequence number. */
void fp_publisher_created(const rmw_publisher_t * publisher, const rmw_node_t * node,
  const rosidl_message_type_support_t * type_support);
void fp_publisher_destroyed(const rmw_publisher_t * publisher);
void fp_subscription_created(const rmw_subscription_t * subscription, const rmw_node_t * node,
  const rosidl_message_type_support_t * type_support);
void fp_subscription_destroyed(const rmw_subscription_t * subscription);
/* "/ns/name" of a node. */
void fp_node_name(const rmw_node_t * node, char * out, size_t size);
/* A type's name from its description ("std_msgs/msg/String", "std_srvs/srv/SetBool"): a
 * message's or a service's (their get_type_description_func); "" if it has none. */
void fp_type_name(const rosidl_runtime_c__type_description__TypeDescription * description,
  char * out, size_t size);
/* A message's or a service's type support's description, or NULL (a macro: the two type
 * supports are different structs with the same member). */
#define FP_TYPE_DESCRIPTION(type_support) \
  ((type_support) != NULL && (type_support)->get_type_description_func != NULL ? \
  (type_support)->get_type_description_func(type_support) : NULL)

/* Numbers the publish and runs the publisher's topic faults: FP_CONSUMED when a fault
 * took the message (dropped, or held for later), FP_PASS to publish it now. Exactly one
 * of ros_message and serialized is given. An idle publish (no fault, no tap, nothing
 * held) takes no lock: the publisher is found in a lock-free index (fp_handle_index.h). */
int fp_intercept_publish(const rmw_publisher_t * publisher, const void * ros_message,
  const rmw_serialized_message_t * serialized);

/* The subscriber placement's field edits on a message subscription just took and kept
 * (ros_message typed, or serialized; either may be NULL). */
void fp_intercept_taken(const rmw_subscription_t * subscription, void * ros_message,
  rmw_serialized_message_t * serialized, const rmw_message_info_t * info);

/* 0 if the edits fit the type of every endpoint of topic in this process; else -1 with
 * the reason in why (corrupt_fields' install). */
struct fp_field_edits;
int fp_publishers_check_fields(const char * topic, const struct fp_field_edits * edits,
  char * why, size_t size);

/* 1 if the message subscription just took (info) is dropped by an installed fault. */
int fp_intercept_take(const rmw_subscription_t * subscription, const rmw_message_info_t * info);

#endif  /* FP_SHIM_H_ */
