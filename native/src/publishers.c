/* The publisher registry and the publish interception (see fp_shim.h). */
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fp_faults.h"
#include "fp_shim.h"

struct fp_publisher {
  const rmw_publisher_t * handle;
  char node[FP_NAME_SIZE];
  char topic[FP_NAME_SIZE];
  char identity[FP_NAME_SIZE + 16];
  atomic_uint_fast64_t seq;
  uint64_t bases[FP_MAX_FAULTS];  /* the draw keys of this publisher, per fault slot */
  uint64_t serials[FP_MAX_FAULTS];
  struct fp_publisher * next;
};

static struct fp_publisher * publishers;
static pthread_rwlock_t publishers_lock = PTHREAD_RWLOCK_INITIALIZER;

static void node_name(const rmw_node_t * node, char * out, size_t size)
{
  const char * ns = node->namespace_ != NULL ? node->namespace_ : "/";
  size_t len = strlen(ns);
  snprintf(out, size, "%s%s%s", ns, (len > 0 && ns[len - 1] == '/') ? "" : "/", node->name);
}

void fp_publisher_created(const rmw_publisher_t * publisher, const rmw_node_t * node,
  const rosidl_message_type_support_t * type_support)
{
  (void)type_support;  /* kept for the delay's serialisation (not yet here) */
  struct fp_publisher * entry = calloc(1, sizeof *entry);
  if (entry == NULL) {
    return;  /* the publisher works, unfaulted */
  }
  entry->handle = publisher;
  node_name(node, entry->node, sizeof entry->node);
  snprintf(entry->topic, sizeof entry->topic, "%s", publisher->topic_name);
  pthread_rwlock_wrlock(&publishers_lock);
  int index = 0;
  for (struct fp_publisher * p = publishers; p != NULL; p = p->next) {
    if (strcmp(p->node, entry->node) == 0 && strcmp(p->topic, entry->topic) == 0) {
      ++index;
    }
  }
  snprintf(entry->identity, sizeof entry->identity, "%s#%d", entry->node, index);
  entry->next = publishers;
  publishers = entry;
  pthread_rwlock_unlock(&publishers_lock);
}

void fp_publisher_destroyed(const rmw_publisher_t * publisher)
{
  pthread_rwlock_wrlock(&publishers_lock);
  for (struct fp_publisher ** p = &publishers; *p != NULL; p = &(*p)->next) {
    if ((*p)->handle == publisher) {
      struct fp_publisher * gone = *p;
      *p = gone->next;
      free(gone);
      break;
    }
  }
  pthread_rwlock_unlock(&publishers_lock);
}

int fp_intercept_publish(const rmw_publisher_t * publisher, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  (void)ros_message; (void)serialized;
  int verdict = FP_PASS;
  pthread_rwlock_rdlock(&publishers_lock);
  struct fp_publisher * entry = publishers;
  while (entry != NULL && entry->handle != publisher) {
    entry = entry->next;
  }
  if (entry != NULL) {
    /* Every publish is numbered, faulted or not: the seeded choices key on it. */
    uint64_t seq = atomic_fetch_add(&entry->seq, 1) + 1;
    if (fp_active_faults() > 0 &&
      fp_drop_decision(entry->topic, entry->identity, seq, entry->bases, entry->serials))
    {
      verdict = FP_CONSUMED;
    }
  }
  pthread_rwlock_unlock(&publishers_lock);
  return verdict;
}
