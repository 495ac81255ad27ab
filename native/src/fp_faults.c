/* See fp_faults.h. One mutex over the table: taken only when some fault is installed
 * (fp_active_faults is read first, without it). */
#include "fp_faults.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <string.h>

#include "fp_seeded.h"

static struct fp_fault table[FP_MAX_FAULTS];
static pthread_mutex_t table_lock = PTHREAD_MUTEX_INITIALIZER;
static atomic_int active;
static uint64_t next_serial = 1;

static void copy_name(char * to, const char * from, size_t size)
{
  strncpy(to, from, size - 1);
  to[size - 1] = '\0';
}

static struct fp_fault * find(const char * id)
{
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    if (table[i].kind != FP_KIND_NONE && strcmp(table[i].id, id) == 0) {
      return &table[i];
    }
  }
  return NULL;
}

static int applies_to(const struct fp_fault * f, const char * node)
{
  if (f->nodes[0] == '\0') {
    return 1;
  }
  char needle[FP_NAME_SIZE + 2];
  snprintf(needle, sizeof needle, ",%s,", node);
  return strstr(f->nodes, needle) != NULL;
}

int fp_install_drop(const char * id, const char * topic, double rate, long long seed,
  long long salt, const char * nodes)
{
  int all_nodes = nodes == NULL || strcmp(nodes, "*") == 0;
  if (strlen(id) >= FP_ID_SIZE || strlen(topic) >= FP_NAME_SIZE ||
    (!all_nodes && strlen(nodes) + 3 > FP_NODES_SIZE))
  {
    return -1;
  }
  pthread_mutex_lock(&table_lock);
  struct fp_fault * slot = find(id);
  for (int i = 0; slot == NULL && i < FP_MAX_FAULTS; ++i) {
    if (table[i].kind == FP_KIND_NONE) {
      slot = &table[i];
      atomic_fetch_add(&active, 1);
    }
  }
  if (slot == NULL) {
    pthread_mutex_unlock(&table_lock);
    return -1;
  }
  memset(slot, 0, sizeof *slot);
  copy_name(slot->id, id, sizeof slot->id);
  copy_name(slot->topic, topic, sizeof slot->topic);
  if (!all_nodes) {
    snprintf(slot->nodes, sizeof slot->nodes, ",%s,", nodes);
  }
  slot->seed = seed;
  slot->salt = salt;
  slot->threshold = fp_threshold(rate, &slot->all);
  slot->serial = next_serial++;
  slot->kind = FP_KIND_DROP;
  pthread_mutex_unlock(&table_lock);
  return 0;
}

int fp_remove_fault(const char * id, uint64_t * seen, uint64_t * dropped)
{
  pthread_mutex_lock(&table_lock);
  struct fp_fault * slot = find(id);
  if (slot != NULL) {
    *seen = slot->seen;
    *dropped = slot->dropped;
    slot->kind = FP_KIND_NONE;
    atomic_fetch_sub(&active, 1);
  }
  pthread_mutex_unlock(&table_lock);
  return slot != NULL;
}

int fp_clear_faults(void)
{
  int removed = 0;
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    if (table[i].kind != FP_KIND_NONE) {
      table[i].kind = FP_KIND_NONE;
      ++removed;
    }
  }
  atomic_store(&active, 0);
  pthread_mutex_unlock(&table_lock);
  return removed;
}

int fp_fault_counters(const char * id, uint64_t * seen, uint64_t * dropped)
{
  pthread_mutex_lock(&table_lock);
  struct fp_fault * slot = find(id);
  if (slot != NULL) {
    *seen = slot->seen;
    *dropped = slot->dropped;
  }
  pthread_mutex_unlock(&table_lock);
  return slot != NULL;
}

int fp_active_faults(void)
{
  return atomic_load_explicit(&active, memory_order_relaxed);
}

size_t fp_describe_counters(char * out, size_t size)
{
  size_t used = 0;
  out[0] = '\0';
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    if (table[i].kind == FP_KIND_NONE) {
      continue;
    }
    int n = snprintf(out + used, size - used, "%s%s:%llu:%llu", used ? " " : "", table[i].id,
        (unsigned long long)table[i].seen, (unsigned long long)table[i].dropped);
    if (n < 0 || (size_t)n >= size - used) {
      out[used] = '\0';
      break;
    }
    used += (size_t)n;
  }
  pthread_mutex_unlock(&table_lock);
  return used;
}

int fp_drop_decision(const char * topic, const char * node, const char * identity, uint64_t seq,
  uint64_t * bases, uint64_t * serials)
{
  int dropped = 0;
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    struct fp_fault * f = &table[i];
    if (f->kind != FP_KIND_DROP || strcmp(f->topic, topic) != 0 || !applies_to(f, node)) {
      continue;
    }
    if (serials[i] != f->serial) {
      int ok = 0;
      bases[i] = fp_identity_base(f->seed, f->topic, f->salt, "", identity, &ok);
      serials[i] = ok ? f->serial : 0;
    }
    f->seen += 1;
    /* As drop_if_any: the first fault that chooses a message drops (and counts) it; the
     * faults after it do not see it. */
    if (fp_chooses(bases[i], seq, f->threshold, f->all)) {
      f->dropped += 1;
      dropped = 1;
      break;
    }
  }
  pthread_mutex_unlock(&table_lock);
  return dropped;
}
