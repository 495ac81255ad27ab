/* See fp_faults.h. One mutex over the table: taken only when some fault is installed
 * (fp_active_faults is read first, without it). */
#include "fp_faults.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fp_fields.h"
#include "fp_publish_work.h"
#include "fp_received.h"
#include "fp_seeded.h"

/* The noise draws' stream (field_edits.STREAM). */
#define FIELDS_STREAM "corrupt_fields"

static struct fp_fault table[FP_MAX_FAULTS];
static pthread_mutex_t table_lock = PTHREAD_MUTEX_INITIALIZER;
static atomic_int active;
atomic_int fp_publish_work;  /* fp_publish_work.h */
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

/* What a slot owns, freed when its fault goes. */
static void release(struct fp_fault * f)
{
  free(f->fields);
  f->fields = NULL;
  free(f->schedule);
  f->schedule = NULL;
}

/* A scheduled fault's value now (under the lock): as ScheduledValue.now(). */
static void follow(struct fp_fault * f)
{
  if (f->schedule != NULL) {
    double t_s = f->origin_ns == 0 ? 0.0 : (double)(fp_wall_ns() - f->origin_ns) / 1e9;
    f->set_value(f, fp_schedule_at(f->schedule, t_s));
  }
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

/* The slot for id, taken or new (under the lock); NULL if the table is full. */
static struct fp_fault * claim(const char * id)
{
  struct fp_fault * slot = find(id);
  for (int i = 0; slot == NULL && i < FP_MAX_FAULTS; ++i) {
    if (table[i].kind == FP_KIND_NONE) {
      slot = &table[i];
      atomic_fetch_add(&active, 1);
      fp_publish_work_add(1);
    }
  }
  return slot;
}

static int fits(const char * id, const char * topic, const char * nodes, int all_nodes)
{
  return strlen(id) < FP_ID_SIZE && strlen(topic) < FP_NAME_SIZE &&
         (all_nodes || strlen(nodes) + 3 <= FP_NODES_SIZE);
}

/* Installs proto (its kind's fields set) as fault id on topic, in id's slot or a new one;
 * 0, or -1 when the table is full or a name does not fit. */
int fp_install_fault(struct fp_fault * proto, const char * id, const char * topic,
  const char * nodes)
{
  int all_nodes = nodes == NULL || strcmp(nodes, "*") == 0;
  if (!fits(id, topic, nodes, all_nodes)) {
    return -1;
  }
  copy_name(proto->id, id, sizeof proto->id);
  copy_name(proto->topic, topic, sizeof proto->topic);
  if (!all_nodes) {
    snprintf(proto->nodes, sizeof proto->nodes, ",%s,", nodes);
  }
  pthread_mutex_lock(&table_lock);
  struct fp_fault * slot = claim(id);
  struct fp_fault replaced = {.kind = FP_KIND_NONE};
  if (slot != NULL) {
    replaced = *slot;  /* a fault of the same id, replaced: its held messages go on */
    proto->serial = next_serial++;
    *slot = *proto;
    if (replaced.kind != FP_KIND_NONE) {
      /* A newer generation (a placement move): the fault goes on counting from what it
       * counted at its old place, as the Python agent's table does. */
      slot->seen += replaced.seen;
      slot->dropped += replaced.dropped;
      slot->delayed += replaced.delayed;
      slot->overflowed += replaced.overflowed;
      slot->duplicated += replaced.duplicated;
      slot->reordered += replaced.reordered;
      slot->mutated += replaced.mutated;
    }
  }
  pthread_mutex_unlock(&table_lock);
  if (replaced.kind != FP_KIND_NONE) {
    fp_fault_removed(&replaced);
    release(&replaced);  /* its edits and schedule are owned by the slot it left */
  }
  return slot != NULL ? 0 : -1;
}

const char * fp_follow_schedule(int installed, const char * id, struct fp_schedule * schedule,
  void (*set_value)(struct fp_fault * fault, double value))
{
  struct fp_fault * f = NULL;
  if (installed == 0 && schedule != NULL) {
    pthread_mutex_lock(&table_lock);
    f = find(id);
    if (f != NULL) {
      f->set_value = set_value;
      f->schedule = schedule;
    }
    pthread_mutex_unlock(&table_lock);
  }
  if (f == NULL) {
    free(schedule);
  }
  return installed == 0 ? NULL : "fault table full";
}

void fp_set_rate(struct fp_fault * fault, double rate)
{
  fault->threshold = fp_threshold(rate, &fault->all);
}

const char * fp_install_seeded(struct fp_fault * proto, const char * id, const char * topic,
  const char * nodes, struct fp_seeded_words words, enum fp_kind received_kind,
  const char * stream, const char * (*check)(const char * topic))
{
  double rate = 0.0;
  struct fp_schedule * schedule = NULL;
  const char * refused = fp_parse_scheduled_choice(id, words.rate, words.seed, words.salt,
      &rate, &schedule, &proto->seed, &proto->salt);
  if (refused == NULL && check != NULL) {
    refused = check(topic);
  }
  if (refused == NULL && received_kind != FP_KIND_NONE &&
    fp_received_fault(proto, received_kind, topic, stream) != 0)
  {
    refused = "the fault's key is too long";
  }
  if (refused != NULL) {
    free(schedule);
    return refused;
  }
  fp_set_rate(proto, rate);
  return fp_follow_schedule(fp_install_fault(proto, id, topic, nodes), id, schedule,
           fp_set_rate);
}

int fp_start_schedule(const char * id, int64_t origin_ns)
{
  pthread_mutex_lock(&table_lock);
  struct fp_fault * f = find(id);
  if (f != NULL) {
    f->origin_ns = origin_ns;
  }
  pthread_mutex_unlock(&table_lock);
  return f != NULL;
}

int fp_install_delay(const char * id, const char * topic, double ms, double jitter_ms,
  const char * nodes)
{
  struct fp_fault f = {.kind = FP_KIND_DELAY, .ms = ms, .jitter_ms = jitter_ms};
  return fp_install_fault(&f, id, topic, nodes);
}

double fp_delay_hold_ms(const char * topic, const char * node, double (*draw)(double))
{
  double total = -1.0;
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    struct fp_fault * f = &table[i];
    if (f->kind == FP_KIND_DELAY && strcmp(f->topic, topic) == 0 && applies_to(f, node)) {
      follow(f);
      total = (total < 0.0 ? 0.0 : total) + f->ms + (f->jitter_ms > 0.0 ? draw(f->jitter_ms) : 0.0);
      f->seen += 1;
    }
  }
  pthread_mutex_unlock(&table_lock);
  return total;
}

void fp_delay_counted(const char * topic, const char * node, int held)
{
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    struct fp_fault * f = &table[i];
    if (f->kind == FP_KIND_DELAY && strcmp(f->topic, topic) == 0 && applies_to(f, node)) {
      if (held) {
        f->delayed += 1;
      } else {
        f->overflowed += 1;
      }
    }
  }
  pthread_mutex_unlock(&table_lock);
}

int64_t fp_wall_ns(void)
{
  struct timespec now;
  clock_gettime(CLOCK_REALTIME, &now);
  return (int64_t)now.tv_sec * 1000000000LL + now.tv_nsec;
}

int fp_drop_received(const char * topic, const char * node, int64_t source_timestamp,
  uint64_t publication_seq)
{
  int dropped = 0;
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    struct fp_fault * f = &table[i];
    if (f->kind != FP_KIND_DROP_RECEIVED || strcmp(f->topic, topic) != 0 ||
      !applies_to(f, node) || (source_timestamp > 0 && source_timestamp < f->since_ns))
    {
      continue;
    }
    follow(f);
    f->seen += 1;
    int chosen = f->bursty && publication_seq > 0 ?
      /* BurstChoice.chooses_received: the chain over the publication numbers */
      fp_burst_chooses(&f->chain, f->base_received, publication_seq) :
      fp_chooses_received(f->base_received, source_timestamp, publication_seq, f->threshold,
        f->all);
    if (chosen)
    {
      f->dropped += 1;
      dropped = 1;
      break;
    }
  }
  pthread_mutex_unlock(&table_lock);
  return dropped;
}

int fp_append_counters(char * out, size_t size, size_t * used, const char * id,
  const uint64_t values[FP_COUNTERS])
{
  size_t at = *used;
  if (at >= size) {
    return 0;
  }
  int n = snprintf(out + at, size - at, "%s%s:%llu:%llu:%llu:%llu:%llu:%llu:%llu",
      at > 0 ? " " : "", id, (unsigned long long)values[0], (unsigned long long)values[1],
      (unsigned long long)values[2], (unsigned long long)values[3],
      (unsigned long long)values[4], (unsigned long long)values[5],
      (unsigned long long)values[6]);
  if (n < 0 || (size_t)n >= size - at) {
    out[at] = '\0';
    return 0;
  }
  *used = at + (size_t)n;
  return 1;
}

static int describe(const struct fp_fault * f, char * out, size_t size, size_t * used)
{
  const uint64_t values[FP_COUNTERS] = {f->seen, f->dropped, f->delayed, f->overflowed,
    f->duplicated, f->reordered, f->mutated};
  return fp_append_counters(out, size, used, f->id, values);
}

int fp_remove_fault(const char * id, char * counters, size_t size)
{
  pthread_mutex_lock(&table_lock);
  struct fp_fault * slot = find(id);
  struct fp_fault last;
  size_t used = 0;
  counters[0] = '\0';
  if (slot != NULL) {
    describe(slot, counters, size, &used);
    last = *slot;
    slot->kind = FP_KIND_NONE;
    release(slot);
    atomic_fetch_sub(&active, 1);
    fp_publish_work_add(-1);
  }
  pthread_mutex_unlock(&table_lock);
  if (slot != NULL) {
    fp_fault_removed(&last);
  }
  return slot != NULL;
}

int fp_clear_faults(void)
{
  int removed = 0;
  static struct fp_fault gone[FP_MAX_FAULTS];  /* only the control thread clears */
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    if (table[i].kind != FP_KIND_NONE) {
      gone[removed++] = table[i];
      table[i].kind = FP_KIND_NONE;
      release(&table[i]);
    }
  }
  fp_publish_work_add(-atomic_exchange(&active, 0));
  pthread_mutex_unlock(&table_lock);
  for (int i = 0; i < removed; ++i) {
    fp_fault_removed(&gone[i]);
  }
  return removed;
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
    if (table[i].kind != FP_KIND_NONE && !describe(&table[i], out, size, &used)) {
      break;
    }
  }
  pthread_mutex_unlock(&table_lock);
  return used;
}

int fp_fault_counters(const char * id, char * out, size_t size)
{
  size_t used = 0;
  out[0] = '\0';
  pthread_mutex_lock(&table_lock);
  const struct fp_fault * f = find(id);
  if (f != NULL) {
    describe(f, out, size, &used);
  }
  pthread_mutex_unlock(&table_lock);
  return f != NULL;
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
    int ok = 0;
    uint64_t base = fp_publisher_base(f, i, "", identity, bases, serials, &ok);
    follow(f);
    f->seen += 1;
    /* As drop_if_any: the first fault that chooses a message drops (and counts) it; the
     * faults after it do not see it. */
    if (f->bursty ? fp_burst_chooses(&f->chain, base, seq) :
      fp_chooses(base, seq, f->threshold, f->all))
    {
      f->dropped += 1;
      dropped = 1;
      break;
    }
  }
  pthread_mutex_unlock(&table_lock);
  return dropped;
}

int fp_kind_open(enum fp_kind kind, const char * topic)
{
  int open = 0;
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS && !open; ++i) {
    open = table[i].kind == kind && strcmp(table[i].topic, topic) == 0;
  }
  pthread_mutex_unlock(&table_lock);
  return open;
}

int fp_each_fault(enum fp_kind kind, const char * topic, const char * node,
  int (*visit)(struct fp_fault * fault, int slot, void * context), void * context)
{
  int result = 0;
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS && result == 0; ++i) {
    struct fp_fault * f = &table[i];
    if (f->kind == kind && strcmp(f->topic, topic) == 0 && applies_to(f, node)) {
      follow(f);
      result = visit(f, i, context);
    }
  }
  pthread_mutex_unlock(&table_lock);
  return result;
}

uint64_t fp_publisher_base(const struct fp_fault * fault, int slot, const char * stream,
  const char * identity, uint64_t * bases, uint64_t * serials, int * ok)
{
  int fresh = 0;
  uint64_t * word = fp_publisher_word(fault, slot, bases, serials, &fresh);
  *ok = 1;
  if (fresh) {
    *word = fp_identity_base(fault->seed, fault->topic, fault->salt, stream, identity, ok);
    serials[slot] = *ok ? fault->serial : 0;
  }
  return *word;
}

uint64_t * fp_publisher_word(const struct fp_fault * fault, int slot, uint64_t * bases,
  uint64_t * serials, int * fresh)
{
  *fresh = serials[slot] != fault->serial;
  if (*fresh) {
    bases[slot] = 0;
    serials[slot] = fault->serial;
  }
  return &bases[slot];
}

int fp_install_fields(const char * id, const char * topic, long long seed, const char * nodes,
  const struct fp_field_edits * edits, int received)
{
  struct fp_fault f = {.kind = received ? FP_KIND_FIELDS_RECEIVED : FP_KIND_FIELDS,
    .seed = seed, .since_ns = fp_wall_ns()};
  int ok = 0;
  f.base_received = fp_identity_base(seed, topic, 0, FIELDS_STREAM, "rx", &ok);
  f.fields = malloc(sizeof *f.fields);
  if (f.fields == NULL || !ok) {
    free(f.fields);
    return -1;
  }
  *f.fields = *edits;
  int ret = fp_install_fault(&f, id, topic, nodes);
  if (ret != 0) {
    free(f.fields);
  }
  return ret;
}

size_t fp_fields_applying(const char * topic, const char * node,
  const struct fp_message_key * key, struct fp_field_edits * out, uint64_t * keys)
{
  size_t count = 0;
  enum fp_kind kind = key->received ? FP_KIND_FIELDS_RECEIVED : FP_KIND_FIELDS;
  pthread_mutex_lock(&table_lock);
  for (int i = 0; i < FP_MAX_FAULTS && count < FP_MAX_FIELD_FAULTS; ++i) {
    struct fp_fault * f = &table[i];
    if (f->kind != kind || strcmp(f->topic, topic) != 0 || !applies_to(f, node) ||
      (key->received && key->source_timestamp > 0 && key->source_timestamp < f->since_ns))
    {
      continue;
    }
    int ok = 1;
    uint64_t message;
    if (key->received) {  /* seeded.SeededChoice.chooses_received's draw */
      message = fp_mix64(fp_mix64(f->base_received ^ (uint64_t)key->source_timestamp) ^
        key->seq);
    } else {
      message = fp_mix64(fp_identity_base(f->seed, f->topic, 0, FIELDS_STREAM, key->identity,
        &ok) ^ key->seq);
    }
    if (!ok) {
      continue;
    }
    out[count] = *f->fields;
    keys[count++] = message;
    f->seen += 1;
    f->mutated += 1;
  }
  pthread_mutex_unlock(&table_lock);
  return count;
}
