/* See fp_received.h. Each subscription that is faulted here has an rx_sub: its lines
 * (a FIFO per waiting place: the bandwidth link's, the delay's, the ready one) and its
 * per-fault state (reorder's held lines, limit_rate's buckets). A message moves from line
 * to line only under its subscription's lock, which is taken before the fault table's
 * (fp_each_fault), never after it. Time moves a message on lazily: whoever next looks
 * at the subscription (its take, its rmw_wait, the control thread) first moves on what
 * has fallen due (advance), so no thread of ours runs for them. */
#include "fp_received.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <rmw/serialized_message.h>

#include "fp_duplicate.h"
#include "fp_forward.h"
#include "fp_limit_bandwidth.h"
#include "fp_limit_rate.h"
#include "fp_seeded.h"
#include "fp_serialized.h"
#include "fp_shim.h"

#define MAX_HELD 1024       /* reorder.MAX_HELD, per (fault, subscription) */
#define MAX_IN_FLIGHT 1024  /* delay.MAX_IN_FLIGHT, per subscription */
/* While a reorder holds messages at a subscription, its wait wakes at least this often:
 * a removal releases them from the control thread, which cannot wake the wait itself. */
#define HOLDING_POLL_NS 10000000LL

struct rx_msg {
  rmw_serialized_message_t bytes;
  rmw_message_info_t info;
  int64_t due_ns;        /* on the link's or the delay's line: monotonic, when it goes on */
  uint64_t reorder_due;  /* on a reorder line: its line's passed count that releases it */
  uint64_t owner;        /* on the link's line: the limit_bandwidth fault's serial */
  int link_waiting;      /* the link counts it waiting (fp_limit_bandwidth_let_go) */
  struct rx_msg * next;
};

struct rx_fifo {
  struct rx_msg * head;
  struct rx_msg * tail;
  int count;
};

/* A reorder fault's held messages at this subscription (seen by slot, kept for serial). */
struct rx_line {
  uint64_t serial;
  uint64_t passed;
  struct rx_fifo held;
};

struct rx_sub {
  const rmw_subscription_t * handle;
  const void * data;  /* what a wait set holds of it */
  const rosidl_message_type_support_t * type_support;
  char topic[FP_NAME_SIZE];
  char node[FP_NAME_SIZE];
  pthread_mutex_t lock;
  struct rx_fifo link;     /* waiting for a limit_bandwidth link (due: its start) */
  struct rx_fifo delayed;  /* held by delay (due: its release) */
  struct rx_fifo ready;    /* handed out by the next takes */
  struct rx_line lines[FP_MAX_FAULTS];
  uint64_t rate_words[FP_MAX_FAULTS];  /* limit_rate's buckets (fp_publisher_word) */
  uint64_t rate_serials[FP_MAX_FAULTS];
  uint64_t rng;  /* delay's jitter draws */
  struct rx_sub * next;
};

static struct rx_sub * subs;
static pthread_rwlock_t subs_lock = PTHREAD_RWLOCK_INITIALIZER;
/* Messages on every subscription's lines: while 0, takes and waits are not looked at. */
static atomic_int queued;

static int64_t monotonic_ns(void)
{
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (int64_t)now.tv_sec * 1000000000LL + now.tv_nsec;
}

static void push(struct rx_fifo * fifo, struct rx_msg * m)
{
  m->next = NULL;
  if (fifo->tail != NULL) {
    fifo->tail->next = m;
  } else {
    fifo->head = m;
  }
  fifo->tail = m;
  fifo->count += 1;
}

static struct rx_msg * pop(struct rx_fifo * fifo)
{
  struct rx_msg * m = fifo->head;
  if (m != NULL) {
    fifo->head = m->next;
    fifo->tail = fifo->head != NULL ? fifo->tail : NULL;
    fifo->count -= 1;
    m->next = NULL;
  }
  return m;
}

static void discard(struct rx_msg * m)
{
  fp_serialized_discard(&m->bytes);
  free(m);
  atomic_fetch_sub(&queued, 1);
}

static void discard_all(struct rx_fifo * fifo)
{
  for (struct rx_msg * m = pop(fifo); m != NULL; m = pop(fifo)) {
    discard(m);
  }
}

/* A copy of m (a duplicate's), or NULL without memory. */
static struct rx_msg * copy_of(const struct rx_msg * m)
{
  struct rx_msg * c = calloc(1, sizeof *c);
  if (c == NULL || fp_serialized_copy(&c->bytes, NULL, NULL, &m->bytes) != RMW_RET_OK) {
    free(c);
    return NULL;
  }
  c->info = m->info;
  atomic_fetch_add(&queued, 1);
  return c;
}

int fp_received_fault(struct fp_fault * proto, enum fp_kind received_kind, const char * topic,
  const char * stream)
{
  int ok = 0;
  proto->kind = received_kind;
  proto->since_ns = fp_wall_ns();
  proto->base_received = fp_identity_base(proto->seed, topic, proto->salt, stream, "rx", &ok);
  return ok ? 0 : -1;
}

int fp_received_before(const struct fp_fault * fault, int64_t source_timestamp)
{
  return fault->since_ns > 0 && source_timestamp > 0 && source_timestamp < fault->since_ns;
}

/* ------------------------------------------------------------------ the registry */

void fp_rx_created(const rmw_subscription_t * subscription, const char * node,
  const rosidl_message_type_support_t * type_support)
{
  struct rx_sub * s = calloc(1, sizeof *s);
  if (s == NULL) {
    return;  /* the subscription works, without the holding kinds */
  }
  s->handle = subscription;
  s->data = subscription->data;
  s->type_support = type_support;
  snprintf(s->topic, sizeof s->topic, "%s", subscription->topic_name);
  snprintf(s->node, sizeof s->node, "%s", node);
  s->rng = ((uint64_t)(uintptr_t)s ^ (uint64_t)monotonic_ns()) | 1;
  pthread_mutex_init(&s->lock, NULL);
  pthread_rwlock_wrlock(&subs_lock);
  s->next = subs;
  subs = s;
  pthread_rwlock_unlock(&subs_lock);
}

void fp_rx_destroyed(const rmw_subscription_t * subscription)
{
  struct rx_sub * gone = NULL;
  pthread_rwlock_wrlock(&subs_lock);
  for (struct rx_sub ** at = &subs; *at != NULL; at = &(*at)->next) {
    if ((*at)->handle == subscription) {
      gone = *at;
      *at = gone->next;
      break;
    }
  }
  pthread_rwlock_unlock(&subs_lock);
  fp_limit_bandwidth_forget(subscription);
  if (gone == NULL) {
    return;
  }
  discard_all(&gone->link);
  discard_all(&gone->delayed);
  discard_all(&gone->ready);
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    discard_all(&gone->lines[i].held);
  }
  pthread_mutex_destroy(&gone->lock);
  free(gone);
}

/* The rx_sub of subscription (by handle), or of a wait set's data pointer; under
 * subs_lock (read), which the caller holds while it uses it. */
static struct rx_sub * find(const rmw_subscription_t * handle, const void * data)
{
  for (struct rx_sub * s = subs; s != NULL; s = s->next) {
    if (handle != NULL ? s->handle == handle : s->data == data) {
      return s;
    }
  }
  return NULL;
}

/* ------------------------------------------------------------------ the stages */

static void after_link(struct rx_sub * s, struct rx_msg * m, int64_t now);

/* delay (DelayStage.on_receive): held for the sum of the delays that apply, in FIFO order
 * behind what the line already holds; nothing delays it and nothing is held: ready. */
struct delay_total {
  int64_t source_timestamp;
  uint64_t * rng;
  double ms;
  int applied;
  int held;  /* the second pass: count delayed (1) or overflowed (0) */
};

static int add_delay(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  struct delay_total * t = context;
  if (fp_received_before(fault, t->source_timestamp)) {
    return 0;
  }
  uint64_t x = *t->rng;  /* xorshift64*, as delay.c's jitter_draw */
  x ^= x >> 12;
  x ^= x << 25;
  x ^= x >> 27;
  *t->rng = x;
  double unit = (double)((x * 0x2545F4914F6CDD1DULL) >> 11) / 9007199254740992.0;
  t->ms += fault->ms + (fault->jitter_ms > 0.0 ? (unit - 0.5) * fault->jitter_ms : 0.0);
  t->applied = 1;
  fault->seen += 1;
  return 0;
}

static int count_delay(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  struct delay_total * t = context;
  if (!fp_received_before(fault, t->source_timestamp)) {
    fault->delayed += t->held ? 1 : 0;
    fault->overflowed += t->held ? 0 : 1;
  }
  return 0;
}

static void to_delay(struct rx_sub * s, struct rx_msg * m, int64_t now)
{
  struct delay_total t = {m->info.source_timestamp, &s->rng, 0.0, 0, 0};
  fp_each_fault(FP_KIND_DELAY_RECEIVED, s->topic, s->node, add_delay, &t);
  if (!t.applied && s->delayed.head == NULL) {
    push(&s->ready, m);
    return;
  }
  t.held = s->delayed.count < MAX_IN_FLIGHT;
  if (t.applied) {
    fp_each_fault(FP_KIND_DELAY_RECEIVED, s->topic, s->node, count_delay, &t);
  }
  if (!t.held) {
    discard(m);  /* the line is full: dropped */
    return;
  }
  int64_t hold_ns = t.ms > 0.0 ? (int64_t)(t.ms * 1e6) : 0;
  m->due_ns = now + hold_ns;
  if (s->delayed.tail != NULL && s->delayed.tail->due_ns > m->due_ns) {
    m->due_ns = s->delayed.tail->due_ns;  /* FIFO: never before the one held before it */
  }
  push(&s->delayed, m);
}

/* reorder (ReorderStage.on_receive): the items pass each reorder fault in slot order;
 * a chosen one is held on that fault's line until hold more have passed it, and goes on
 * right after the one that completed the count. Nested reorders compose so: what one
 * releases passes the next. */
struct reordering {
  struct rx_sub * sub;
  int64_t source_timestamp;  /* the entering message's: whether a fault applies */
  struct rx_fifo items;
};

static int reorder_fault(struct fp_fault * fault, int slot, void * context)
{
  struct reordering * r = context;
  if (fp_received_before(fault, r->source_timestamp)) {
    return 0;
  }
  struct rx_line * line = &r->sub->lines[slot];
  if (line->serial != fault->serial) {
    discard_all(&line->held);  /* an earlier fault's, already released: none left */
    line->serial = fault->serial;
    line->passed = 0;
  }
  struct rx_fifo out = {NULL, NULL, 0};
  for (struct rx_msg * m = pop(&r->items); m != NULL; m = pop(&r->items)) {
    int chosen = fp_chooses_received(fault->base_received, m->info.source_timestamp,
        m->info.publication_sequence_number, fault->threshold, fault->all);
    fault->seen += 1;
    if (chosen && line->held.count < MAX_HELD) {
      fault->reordered += 1;
      m->reorder_due = line->passed + (uint64_t)fault->hold;
      push(&line->held, m);
      continue;
    }
    if (chosen) {
      fault->overflowed += 1;
    }
    push(&out, m);
    if (line->held.head != NULL) {
      line->passed += 1;
      while (line->held.head != NULL && line->held.head->reorder_due <= line->passed) {
        push(&out, pop(&line->held));
      }
    }
  }
  r->items = out;
  return 0;
}

static void after_link(struct rx_sub * s, struct rx_msg * m, int64_t now)
{
  struct reordering r = {s, m->info.source_timestamp, {NULL, NULL, 0}};
  push(&r.items, m);
  fp_each_fault(FP_KIND_REORDER_RECEIVED, s->topic, s->node, reorder_fault, &r);
  for (struct rx_msg * out = pop(&r.items); out != NULL; out = pop(&r.items)) {
    to_delay(s, out, now);
  }
}

/* limit_bandwidth (LimitBandwidthStage.on_receive): the subscription is the link; a
 * message that waits for it goes on at its start, through reorder and delay. */
static void to_link(struct rx_sub * s, struct rx_msg * m, int64_t now)
{
  double wait_s = 0.0;
  uint64_t serial = 0;
  if (fp_limit_bandwidth_reserve(FP_KIND_LIMIT_BANDWIDTH_RECEIVED, s->handle, s->topic,
    s->node, m->bytes.buffer_length, m->info.source_timestamp, &wait_s, &serial) ==
    FP_LINK_TAKEN)
  {
    discard(m);  /* overflowed */
    return;
  }
  if (wait_s <= 0.0 && s->link.head == NULL) {
    after_link(s, m, now);
    return;
  }
  m->due_ns = now + (int64_t)(wait_s * 1e9);
  m->owner = serial;
  m->link_waiting = wait_s > 0.0;
  if (s->link.tail != NULL && s->link.tail->due_ns > m->due_ns) {
    m->due_ns = s->link.tail->due_ns;
  }
  push(&s->link, m);
}

/* Moves on what has fallen due by now: the link's starts, then the delay's releases. */
static void advance(struct rx_sub * s, int64_t now)
{
  while (s->link.head != NULL && s->link.head->due_ns <= now) {
    struct rx_msg * started = pop(&s->link);
    if (started->link_waiting) {
      fp_limit_bandwidth_let_go(started->owner, s->handle);
    }
    after_link(s, started, now);
  }
  while (s->delayed.head != NULL && s->delayed.head->due_ns <= now) {
    push(&s->ready, pop(&s->delayed));
  }
}

/* ------------------------------------------------------------------ the take path */

int fp_rx_rate_limited(const rmw_subscription_t * subscription, const char * topic,
  const char * node, const rmw_message_info_t * info)
{
  int dropped = 0;
  pthread_rwlock_rdlock(&subs_lock);
  struct rx_sub * s = find(subscription, NULL);
  if (s != NULL) {
    pthread_mutex_lock(&s->lock);
    dropped = fp_limit_rate_drops_received(topic, node, info->source_timestamp,
        s->rate_words, s->rate_serials);
    pthread_mutex_unlock(&s->lock);
  }
  pthread_rwlock_unlock(&subs_lock);
  return dropped;
}

static int any_fault(struct fp_fault * fault, int slot, void * context)
{
  (void)fault; (void)slot; (void)context;
  return 1;
}

/* 1 if a holding kind at the subscriptions is installed on s's topic for its node. */
static int holding_faults(const struct rx_sub * s)
{
  static const enum fp_kind holding[] = {FP_KIND_DUPLICATE_RECEIVED,
    FP_KIND_LIMIT_BANDWIDTH_RECEIVED, FP_KIND_REORDER_RECEIVED, FP_KIND_DELAY_RECEIVED};
  for (size_t i = 0; i < sizeof holding / sizeof holding[0]; ++i) {
    if (fp_each_fault(holding[i], s->topic, s->node, any_fault, NULL)) {
      return 1;
    }
  }
  return 0;
}

static int lines_empty(const struct rx_sub * s)
{
  if (s->link.head != NULL || s->delayed.head != NULL || s->ready.head != NULL) {
    return 0;
  }
  for (int i = 0; i < FP_MAX_FAULTS; ++i) {
    if (s->lines[i].held.head != NULL) {
      return 0;
    }
  }
  return 1;
}

int fp_rx_admit(const rmw_subscription_t * subscription, const void * ros_message,
  const rmw_serialized_message_t * serialized, const rmw_message_info_t * info)
{
  if ((ros_message == NULL && serialized == NULL) ||
    (fp_active_faults() == 0 && atomic_load(&queued) == 0))
  {
    return FP_PASS;
  }
  int verdict = FP_PASS;
  pthread_rwlock_rdlock(&subs_lock);
  struct rx_sub * s = find(subscription, NULL);
  if (s != NULL) {
    pthread_mutex_lock(&s->lock);
    struct rx_msg * m = NULL;
    if (holding_faults(s) || !lines_empty(s)) {
      m = calloc(1, sizeof *m);
      if (m != NULL && fp_serialized_copy(&m->bytes, s->type_support, ros_message,
        serialized) != RMW_RET_OK)
      {
        free(m);
        m = NULL;  /* not serializable: handed out as it is */
      }
    }
    if (m != NULL) {
      atomic_fetch_add(&queued, 1);
      m->info = *info;
      int64_t now = monotonic_ns();
      advance(s, now);  /* what fell due goes first */
      int copies = fp_duplicate_copies_received(s->topic, s->node, info->source_timestamp,
          info->publication_sequence_number);
      for (int extra = 1; extra < copies; ++extra) {
        struct rx_msg * c = copy_of(m);
        if (c != NULL) {
          to_link(s, c, now);
        }
      }
      to_link(s, m, now);
      verdict = FP_CONSUMED;
    }
    pthread_mutex_unlock(&s->lock);
  }
  pthread_rwlock_unlock(&subs_lock);
  return verdict;
}

int fp_rx_serve(const rmw_subscription_t * subscription, void * ros_message,
  rmw_serialized_message_t * serialized, rmw_message_info_t * info)
{
  if (atomic_load(&queued) == 0 || (ros_message == NULL && serialized == NULL)) {
    return 0;
  }
  struct rx_msg * m = NULL;
  const rosidl_message_type_support_t * type_support = NULL;
  pthread_rwlock_rdlock(&subs_lock);
  struct rx_sub * s = find(subscription, NULL);
  if (s != NULL) {
    pthread_mutex_lock(&s->lock);
    advance(s, monotonic_ns());
    m = pop(&s->ready);
    type_support = s->type_support;
    pthread_mutex_unlock(&s->lock);
  }
  pthread_rwlock_unlock(&subs_lock);
  if (m == NULL) {
    return 0;
  }
  rmw_ret_t ret = RMW_RET_OK;
  if (serialized != NULL) {
    ret = rmw_serialized_message_resize(serialized, m->bytes.buffer_length);
    if (ret == RMW_RET_OK) {
      memcpy(serialized->buffer, m->bytes.buffer, m->bytes.buffer_length);
      serialized->buffer_length = m->bytes.buffer_length;
    }
  } else {
    ret = fp_real.rmw_deserialize(&m->bytes, type_support, ros_message);
  }
  if (info != NULL) {
    *info = m->info;
  }
  discard(m);
  return ret == RMW_RET_OK ? 1 : -1;
}

/* ------------------------------------------------------------------ the wait path */

int fp_rx_holding(void)
{
  return atomic_load_explicit(&queued, memory_order_relaxed) > 0;
}

int64_t fp_rx_wait_plan(void * const * subscriptions, size_t count)
{
  int64_t until = -1;
  int64_t now = monotonic_ns();
  pthread_rwlock_rdlock(&subs_lock);
  for (size_t i = 0; i < count && until != 0; ++i) {
    struct rx_sub * s = subscriptions[i] != NULL ? find(NULL, subscriptions[i]) : NULL;
    if (s == NULL) {
      continue;
    }
    pthread_mutex_lock(&s->lock);
    advance(s, now);
    int64_t next = s->ready.head != NULL ? 0 : -1;
    const struct rx_msg * lines[] = {s->link.head, s->delayed.head};
    for (size_t l = 0; l < 2 && next != 0; ++l) {
      if (lines[l] != NULL && (next < 0 || lines[l]->due_ns - now < next)) {
        next = lines[l]->due_ns - now;
      }
    }
    if (next != 0 && !lines_empty(s) && (next < 0 || next > HOLDING_POLL_NS)) {
      next = HOLDING_POLL_NS;  /* a reorder holds some: see HOLDING_POLL_NS */
    }
    pthread_mutex_unlock(&s->lock);
    if (next >= 0 && (until < 0 || next < until)) {
      until = next;
    }
  }
  pthread_rwlock_unlock(&subs_lock);
  return until;
}

int fp_rx_ready(const void * data)
{
  int ready = 0;
  pthread_rwlock_rdlock(&subs_lock);
  struct rx_sub * s = find(NULL, data);
  if (s != NULL) {
    pthread_mutex_lock(&s->lock);
    advance(s, monotonic_ns());
    ready = s->ready.head != NULL;
    pthread_mutex_unlock(&s->lock);
  }
  pthread_rwlock_unlock(&subs_lock);
  return ready;
}

/* ------------------------------------------------------------------ removal */

void fp_rx_removed(const struct fp_fault * fault)
{
  if (fault->kind != FP_KIND_REORDER_RECEIVED && fault->kind != FP_KIND_LIMIT_BANDWIDTH_RECEIVED) {
    return;  /* a delay's held messages keep their times (as delay.c's) */
  }
  int64_t now = monotonic_ns();
  pthread_rwlock_rdlock(&subs_lock);
  for (struct rx_sub * s = subs; s != NULL; s = s->next) {
    pthread_mutex_lock(&s->lock);
    advance(s, now);
    if (fault->kind == FP_KIND_REORDER_RECEIVED) {
      /* Everything it held goes on at once, in order, through the stages after it. */
      for (int i = 0; i < FP_MAX_FAULTS; ++i) {
        struct rx_line * line = &s->lines[i];
        if (line->serial == fault->serial) {
          for (struct rx_msg * m = pop(&line->held); m != NULL; m = pop(&line->held)) {
            to_delay(s, m, now);
          }
          line->serial = 0;
        }
      }
    } else {
      /* What waits for its link starts now, in order (nothing overtakes it). */
      struct rx_fifo waiting = s->link;
      s->link = (struct rx_fifo){NULL, NULL, 0};
      for (struct rx_msg * m = pop(&waiting); m != NULL; m = pop(&waiting)) {
        if (m->owner == fault->serial) {
          after_link(s, m, now);
        } else {
          push(&s->link, m);
        }
      }
    }
    pthread_mutex_unlock(&s->lock);
  }
  pthread_rwlock_unlock(&subs_lock);
}

void fp_rx_release_all(void)
{
  int64_t now = monotonic_ns();
  pthread_rwlock_rdlock(&subs_lock);
  for (struct rx_sub * s = subs; s != NULL; s = s->next) {
    pthread_mutex_lock(&s->lock);
    for (struct rx_msg * m = s->link.head; m != NULL; m = m->next) {
      m->due_ns = now;
    }
    for (struct rx_msg * m = s->delayed.head; m != NULL; m = m->next) {
      m->due_ns = now;
    }
    advance(s, now);
    pthread_mutex_unlock(&s->lock);
  }
  pthread_rwlock_unlock(&subs_lock);
}
