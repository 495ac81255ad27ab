/* The endpoint registry and the publish interception (see fp_shim.h). */
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fp_control.h"
#include "fp_delay.h"
#include "fp_duplicate.h"
#include "fp_faults.h"
#include "fp_fields.h"
#include "fp_forward.h"
#include "fp_handle_index.h"
#include "fp_limit_bandwidth.h"
#include "fp_limit_rate.h"
#include "fp_partition.h"
#include "fp_publish_number.h"
#include "fp_publish_work.h"
#include "fp_received.h"
#include "fp_reorder.h"
#include "fp_shim.h"
#include "fp_tap.h"

/* One publisher or subscription. */
struct fp_endpoint {
  const void * handle;
  const rmw_node_t * rmw_node;  /* a subscription's node: partitions ask its graph */
  char node[FP_NAME_SIZE];
  char topic[FP_NAME_SIZE];
  char type[FP_NAME_SIZE];
  char identity[FP_NAME_SIZE + 16];
  const rosidl_message_type_support_t * type_support;
  int index;
  struct fp_publish_number seq;  /* a publisher's publish numbers */
  uint64_t bases[FP_MAX_FAULTS];  /* a publisher's word per fault slot (fp_publisher_word) */
  uint64_t serials[FP_MAX_FAULTS];
  struct fp_endpoint * next;
};

static struct fp_endpoint * publishers;
static struct fp_endpoint * subscriptions;
static pthread_rwlock_t endpoints_lock = PTHREAD_RWLOCK_INITIALIZER;
/* The publishers again, for the publish path's lookup without the lock (written under
 * it): an idle publish pays no lock (docs/performance.md, section 15). */
static struct fp_handle_index publisher_index;
/* The publish path's first look, before the index: a direct-mapped table of
 * 2^FRONT_BITS handles (a fixed hash, one probe, no resize), written under the
 * registry's write lock. A slot is taken only when free and freed only when its handle
 * goes, so while a publisher is live (all the time it publishes) its slot, once it has
 * one, holds its entry and nothing else: a lookup that sees its handle there reads its
 * entry. A publisher whose slot was taken is found in the index. */
#define FRONT_BITS 8
struct front_slot {
  _Alignas(32) _Atomic(const void *) handle;  /* a slot per half cache line */
  void * _Atomic owner;  /* its count's owner (fp_publish_number.h), once it has one */
  struct fp_endpoint * _Atomic entry;
};
static struct front_slot front[1 << FRONT_BITS];

static inline struct front_slot * front_slot(const void * handle)
{
  return &front[fp_handle_slot_of(handle, FRONT_BITS)];
}

void fp_node_name(const rmw_node_t * node, char * out, size_t size)
{
  const char * ns = node->namespace_ != NULL ? node->namespace_ : "/";
  size_t len = strlen(ns);
  snprintf(out, size, "%s%s%s", ns, (len > 0 && ns[len - 1] == '/') ? "" : "/", node->name);
}

void fp_type_name(const rosidl_runtime_c__type_description__TypeDescription * description,
  char * out, size_t size)
{
  out[0] = '\0';
  if (description != NULL && description->type_description.type_name.data != NULL) {
    snprintf(out, size, "%s", description->type_description.type_name.data);
  }
}

static void add(struct fp_endpoint ** list, struct fp_handle_index * index, const char * what,
  const void * handle, const rmw_node_t * node, const char * topic,
  const rosidl_message_type_support_t * type_support)
{
  struct fp_endpoint * entry = calloc(1, sizeof *entry);
  if (entry == NULL) {
    return;  /* the endpoint works, unfaulted */
  }
  entry->handle = handle;
  entry->rmw_node = node;
  fp_node_name(node, entry->node, sizeof entry->node);
  snprintf(entry->topic, sizeof entry->topic, "%s", topic);
  fp_type_name(FP_TYPE_DESCRIPTION(type_support), entry->type, sizeof entry->type);
  entry->type_support = type_support;
  fp_publish_number_init(&entry->seq);
  pthread_rwlock_wrlock(&endpoints_lock);
  if (index != NULL && fp_handle_index_put(index, handle, entry) != 0) {
    pthread_rwlock_unlock(&endpoints_lock);
    free(entry);
    return;  /* the endpoint works, unfaulted */
  }
  struct front_slot * slot = front_slot(handle);
  if (index != NULL &&
    atomic_load_explicit(&slot->handle, memory_order_relaxed) == NULL)
  {
    atomic_store_explicit(&slot->entry, entry, memory_order_relaxed);
    atomic_store_explicit(&slot->owner, NULL, memory_order_relaxed);
    atomic_store_explicit(&slot->handle, handle, memory_order_release);  /* entry first */
  }
  for (struct fp_endpoint * p = *list; p != NULL; p = p->next) {
    if (strcmp(p->node, entry->node) == 0 && strcmp(p->topic, entry->topic) == 0) {
      ++entry->index;
    }
  }
  snprintf(entry->identity, sizeof entry->identity, "%s#%d", entry->node, entry->index);
  entry->next = *list;
  *list = entry;
  pthread_rwlock_unlock(&endpoints_lock);
  fp_control_endpoint(what, '+', entry->node, entry->topic, entry->type, entry->index);
}

static void remove_entry(struct fp_endpoint ** list, struct fp_handle_index * index,
  const char * what, const void * handle)
{
  struct fp_endpoint * gone = NULL;
  pthread_rwlock_wrlock(&endpoints_lock);
  if (index != NULL) {
    fp_handle_index_remove(index, handle);
    struct front_slot * slot = front_slot(handle);
    if (atomic_load_explicit(&slot->handle, memory_order_relaxed) == handle) {
      atomic_store_explicit(&slot->handle, NULL, memory_order_relaxed);
    }
  }
  for (struct fp_endpoint ** p = list; *p != NULL; p = &(*p)->next) {
    if ((*p)->handle == handle) {
      gone = *p;
      *p = gone->next;
      break;
    }
  }
  pthread_rwlock_unlock(&endpoints_lock);
  if (gone != NULL) {
    fp_control_endpoint(what, '-', gone->node, gone->topic, gone->type, gone->index);
    free(gone);
  }
}

void fp_publisher_created(const rmw_publisher_t * publisher, const rmw_node_t * node,
  const rosidl_message_type_support_t * type_support)
{
  add(&publishers, &publisher_index, "pub", publisher, node, publisher->topic_name,
    type_support);
  fp_partition_publisher_created(publisher);
}

void fp_publisher_destroyed(const rmw_publisher_t * publisher)
{
  fp_delay_forget_endpoint(publisher);  /* its link's calls (after_link) use its entry */
  remove_entry(&publishers, &publisher_index, "pub", publisher);
  fp_reorder_forget(publisher);
  fp_limit_bandwidth_forget(publisher);
  fp_delay_forget(publisher);
}

void fp_subscription_created(const rmw_subscription_t * subscription, const rmw_node_t * node,
  const rosidl_message_type_support_t * type_support)
{
  add(&subscriptions, NULL, "sub", subscription, node, subscription->topic_name, type_support);
  char full[FP_NAME_SIZE];
  fp_node_name(node, full, sizeof full);
  fp_rx_created(subscription, full, type_support);
}

void fp_subscription_destroyed(const rmw_subscription_t * subscription)
{
  remove_entry(&subscriptions, NULL, "sub", subscription);
  fp_rx_destroyed(subscription);
}

/* A message the stages passed, to the middleware now. */
static void publish_now(const rmw_publisher_t * publisher, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  if (serialized != NULL) {
    (void)fp_real.rmw_publish_serialized_message(publisher, serialized, NULL);
  } else {
    (void)fp_real.rmw_publish(publisher, ros_message, NULL);
  }
}

/* The stages after reorder: delay, else the middleware now. */
static void publish_onward(const void * ros_message, const rmw_serialized_message_t * serialized,
  void * context)
{
  const struct fp_endpoint * entry = context;
  if (!fp_delay_publish(entry->handle, entry->topic, entry->node, entry->type_support,
    ros_message, serialized))
  {
    publish_now(entry->handle, ros_message, serialized);
  }
}

/* The stages after reorder for a message a link let go (the delay scheduler's thread,
 * under its line's lock): delay, else the middleware now. */
static void publish_onward_released(const void * ros_message,
  const rmw_serialized_message_t * serialized, void * context)
{
  (void)ros_message;  /* a released message is serialized */
  const struct fp_endpoint * entry = context;
  if (!fp_delay_publish_in_release(entry->handle, entry->topic, entry->node,
    entry->type_support, serialized))
  {
    publish_now(entry->handle, NULL, serialized);
  }
}

/* The stages after limit_bandwidth for message seq its link let go: reorder, delay (as
 * the Python chain's release; entry outlives it: fp_publisher_destroyed drops the
 * link's calls before the entry goes). */
static void after_link(const rmw_serialized_message_t * message, uint64_t seq, void * context)
{
  struct fp_endpoint * entry = context;
  if (fp_active_faults() == 0 ||
    !fp_reorder_publish(entry->handle, entry->topic, entry->node, entry->identity, seq,
    entry->bases, entry->serials, entry->type_support, NULL, message,
    publish_onward_released, entry))
  {
    publish_onward_released(NULL, message, entry);
  }
}

/* One copy of message seq through the stages after duplicate: FP_CONSUMED when
 * limit_bandwidth, reorder or delay took it, FP_PASS to publish it now. A line still
 * holding messages (its delay just removed) is asked too, so nothing overtakes them. */
static int after_duplicate(struct fp_endpoint * entry, uint64_t seq, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  if ((fp_active_faults() > 0 || fp_delay_holding()) &&
    fp_limit_bandwidth_publish(entry->handle, entry->topic, entry->node, entry->identity, seq,
    entry->type_support, ros_message, serialized, after_link, entry) == FP_LINK_TAKEN)
  {
    return FP_CONSUMED;
  }
  if (fp_active_faults() > 0 &&
    fp_reorder_publish(entry->handle, entry->topic, entry->node, entry->identity, seq,
    entry->bases, entry->serials, entry->type_support, ros_message, serialized,
    publish_onward, entry))
  {
    return FP_CONSUMED;
  }
  return fp_delay_publish(entry->handle, entry->topic, entry->node, entry->type_support,
           ros_message, serialized) ? FP_CONSUMED : FP_PASS;
}

/* The stages of a publish numbered seq (its publisher's entry), under the endpoints' read
 * lock: FP_CONSUMED or FP_PASS, as fp_intercept_publish. */
static int run_stages(struct fp_endpoint * entry, uint64_t seq, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  int verdict = FP_PASS;
  /* The published stream a capture records: as the node published it, before any fault. */
  if (fp_tapping()) {
    fp_tap_publish(entry->topic, entry->type, entry->identity, seq, entry->type_support,
      ros_message, serialized);
  }
  /* drop, limit_rate, fields, duplicate, limit_bandwidth, reorder, delay: the Python
   * agent's chain order. */
  if (fp_active_faults() == 0 && !fp_delay_holding()) {
    /* nothing decides, and no held message to queue behind (a delay removed) */
  } else if (fp_active_faults() > 0 &&
    (fp_drop_decision(entry->topic, entry->node, entry->identity, seq, entry->bases,
    entry->serials) ||
    fp_limit_rate_drops(entry->topic, entry->node, entry->bases, entry->serials)))
  {
    verdict = FP_CONSUMED;
  } else {
    /* corrupt_fields (after drop and limit_rate, before duplicate): an edited copy goes
     * on in place of the node's message. */
    void * edited = fp_active_faults() > 0 ?
      fp_fields_edited_copy(entry->topic, entry->node,
      &(struct fp_message_key){.identity = entry->identity, .seq = seq},
      entry->type_support, ros_message, serialized) : NULL;
    const void * message = edited != NULL ? edited : ros_message;
    const rmw_serialized_message_t * bytes = edited != NULL ? NULL : serialized;
    int copies = fp_active_faults() > 0 ?
      fp_duplicate_copies(entry->topic, entry->node, entry->identity, seq, entry->bases,
        entry->serials) : 1;
    for (int extra = 1; extra < copies; ++extra) {
      if (after_duplicate(entry, seq, message, bytes) == FP_PASS) {
        publish_now(entry->handle, message, bytes);
      }
    }
    verdict = after_duplicate(entry, seq, message, bytes);
    if (verdict == FP_PASS && edited != NULL) {
      publish_now(entry->handle, edited, NULL);
      verdict = FP_CONSUMED;
    }
    fp_fields_release(entry->type_support, edited);
  }
  return verdict;
}

/* A publish that is not idle: its stages, under the endpoints' read lock. Out of line, so
 * the idle path saves no registers and sets up no frame. */
static __attribute__((noinline)) int publish_busy(struct fp_endpoint * entry, uint64_t seq,
  const void * ros_message, const rmw_serialized_message_t * serialized)
{
  pthread_rwlock_rdlock(&endpoints_lock);
  int verdict = run_stages(entry, seq, ros_message, serialized);
  pthread_rwlock_unlock(&endpoints_lock);
  return verdict;
}

/* A publish the front table or the owner's numbering did not serve: the index (a
 * publisher whose front slot another holds), then the owner's numbering or the shared
 * one (claiming the count on a publisher's first publish). Out of line, as publish_busy,
 * so the idle path saves no registers. */
static __attribute__((noinline)) int publish_slow(const rmw_publisher_t * publisher,
  struct fp_endpoint * entry, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  if (entry == NULL) {
    /* Without the lock: publisher is live while it publishes (rmw forbids destroying
     * it meanwhile), so its entry is too (fp_handle_index.h). */
    entry = fp_handle_index_find(&publisher_index, publisher);
    if (entry == NULL) {
      return FP_PASS;
    }
  }
  uint64_t seq;
  if (!fp_publish_number_owned(&entry->seq, &seq)) {
    seq = fp_publish_number_slow(&entry->seq);
  }
  void * me = __builtin_thread_pointer();
  struct front_slot * slot = front_slot(publisher);
  if (fp_publish_number_owner(&entry->seq) == me &&
    atomic_load_explicit(&slot->handle, memory_order_relaxed) == publisher &&
    atomic_load_explicit(&slot->owner, memory_order_relaxed) != me)
  {
    /* Only the owner writes its own thread pointer here: one who reads it owns the
     * count (the slot is this publisher's until it goes). */
    atomic_store_explicit(&slot->owner, me, memory_order_relaxed);
  }
  if (fp_publish_idle()) {
    return FP_PASS;
  }
  return publish_busy(entry, seq, ros_message, serialized);
}

int fp_intercept_publish(const rmw_publisher_t * publisher, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  /* Every publish is numbered, faulted or not: the seeded choices key on it. Each
   * number once; the publisher's one thread takes it with no locked instruction
   * (fp_publish_number.h), its entry found in the front table. */
  struct front_slot * slot = front_slot(publisher);
  if (atomic_load_explicit(&slot->handle, memory_order_acquire) != publisher) {
    return publish_slow(publisher, NULL, ros_message, serialized);
  }
  struct fp_endpoint * entry = atomic_load_explicit(&slot->entry, memory_order_relaxed);
  uint64_t seq;
  if (atomic_load_explicit(&slot->owner, memory_order_relaxed) != __builtin_thread_pointer() ||
    !fp_publish_number_as_owner(&entry->seq, &seq))
  {
    return publish_slow(publisher, entry, ros_message, serialized);
  }
  if (fp_publish_idle()) {
    return FP_PASS;  /* idle: plain loads and stores, no call, no lock */
  }
  return publish_busy(entry, seq, ros_message, serialized);
}

int fp_intercept_take(const rmw_subscription_t * subscription, const rmw_message_info_t * info)
{
  if (fp_active_faults() == 0 && fp_partition_active() == 0) {
    return 0;
  }
  int dropped = 0;
  const rmw_node_t * node = NULL;
  char node_name[FP_NAME_SIZE] = "";
  char topic[FP_NAME_SIZE] = "";
  pthread_rwlock_rdlock(&endpoints_lock);
  struct fp_endpoint * entry = subscriptions;
  while (entry != NULL && entry->handle != subscription) {
    entry = entry->next;
  }
  if (entry != NULL) {
    node = entry->rmw_node;
    memcpy(node_name, entry->node, sizeof node_name);
    memcpy(topic, entry->topic, sizeof topic);
  }
  pthread_rwlock_unlock(&endpoints_lock);
  /* Outside the registry's lock: a partition may wait for the graph. A partition first
   * (the link), then the drops at the subscriber. */
  if (node != NULL) {
    dropped = fp_partition_cuts(node, node_name, topic, &info->publisher_gid) ||
      fp_drop_received(topic, node_name, info->source_timestamp,
        info->publication_sequence_number) ||
      (fp_active_faults() > 0 && fp_rx_rate_limited(subscription, topic, node_name, info));
  }
  return dropped;
}

void fp_intercept_taken(const rmw_subscription_t * subscription, void * ros_message,
  rmw_serialized_message_t * serialized, const rmw_message_info_t * info)
{
  if (fp_active_faults() == 0) {
    return;
  }
  pthread_rwlock_rdlock(&endpoints_lock);
  struct fp_endpoint * entry = subscriptions;
  while (entry != NULL && entry->handle != subscription) {
    entry = entry->next;
  }
  if (entry != NULL) {
    struct fp_message_key key = {.received = 1, .seq = info->publication_sequence_number,
      .source_timestamp = info->source_timestamp};
    fp_fields_edit_taken(entry->topic, entry->node, &key, entry->type_support, ros_message,
      serialized);
  }
  pthread_rwlock_unlock(&endpoints_lock);
}

int fp_publishers_check_fields(const char * topic, const struct fp_field_edits * edits,
  char * why, size_t size)
{
  int ret = 0;
  pthread_rwlock_rdlock(&endpoints_lock);
  for (int side = 0; side < 2; ++side) {
    struct fp_endpoint * p = side == 0 ? publishers : subscriptions;
    for (; p != NULL && ret == 0; p = p->next) {
      if (strcmp(p->topic, topic) == 0) {
        ret = fp_fields_check_type(edits, p->type_support, why, size);
      }
    }
  }
  pthread_rwlock_unlock(&endpoints_lock);
  return ret;
}
