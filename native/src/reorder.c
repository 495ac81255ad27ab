/* reorder in a native process, as faultplane_agent.interceptors.reorder at a publisher: a
 * seeded choice (the stream "reorder") of a publisher's messages is held, serialized,
 * until hold further messages of that publisher have passed the fault, and is passed on
 * right after the one that completed the count; messages the fault holds do not count.
 * At the fault's removal (or the fail-safe) everything held goes on at once, in order,
 * through the stage after reorder (delay: it may hold them further), as the Python
 * chain's ReorderStage.removed passes them on. The removal's control thread does so under
 * delay's lock, so no publish after it overtakes them; a publish between the fault's
 * leaving the table and that hand-over finds its publisher's lines orphaned and passes
 * them on first itself. One line per (fault, publisher); a line holds at most MAX_HELD
 * messages, past that a chosen message passes in place, counted overflowed. Nested reorders compose as
 * the Python chain's: the faults are passed in slot order, a message held by one is not
 * seen by the ones after it until it is released, and what one releases passes the
 * next ones (each chooses on the message's own sequence number). */
#include "fp_reorder.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fp_delay.h"
#include "fp_forward.h"
#include "fp_keyed.h"
#include "fp_kinds.h"
#include "fp_parse.h"
#include "fp_received.h"
#include "fp_schedule.h"
#include "fp_seeded.h"
#include "fp_serialized.h"

#define MAX_HELD 1024  /* the Python agent's reorder.MAX_HELD */

struct held {
  uint64_t due;  /* passed on once its line's passed count reaches it */
  uint64_t seq;  /* the publisher's number of the message (a later fault's choice) */
  rmw_serialized_message_t message;
  struct held * next;
};

struct line {
  struct fp_keyed key;  /* (fault, publisher) */
  /* what its exit passes its messages on to delay with (set by its first hold) */
  char topic[FP_NAME_SIZE];
  char node[FP_NAME_SIZE];
  const rosidl_message_type_support_t * type_support;
  uint64_t passed;
  int count;
  struct held * head;
  struct held * tail;
};

/* Every line of the process (struct line); a publisher's own thread reads and changes
 * its lines, the control thread releases a removed fault's. */
static struct fp_keyed * lines;
static pthread_mutex_t lines_lock = PTHREAD_MUTEX_INITIALIZER;
static atomic_int lines_holding;  /* lines that held a message: a publish looks for orphans */

/* What passes the reorder faults, in order: the publisher's message (held NULL, borrowed)
 * or messages an earlier reorder fault released (held, owned). */
struct item {
  struct held * held;
  uint64_t seq;
};

struct passing {
  const rmw_publisher_t * publisher;
  const char * topic;
  const char * node;
  const char * identity;
  uint64_t * bases;
  uint64_t * serials;
  const rosidl_message_type_support_t * type_support;
  const void * ros_message;
  const rmw_serialized_message_t * serialized;
  struct item items[MAX_HELD + 1];  /* what has passed the faults so far */
  int count;
  int reordered;  /* 1 once a fault held or released something */
  uint64_t visited[FP_MAX_FAULTS];  /* the serials of the faults it passed */
  int visited_count;
};

static void append(struct line * line, struct held * h)
{
  h->next = NULL;
  if (line->tail != NULL) {
    line->tail->next = h;
  } else {
    line->head = h;
  }
  line->tail = h;
  line->count += 1;
}

/* Holds item on line (counted by the caller); 0 if the line is full or it cannot be
 * copied. */
static int hold_back(struct line * line, const struct fp_fault * fault, struct passing * p,
  struct item * item)
{
  struct held * h = item->held;
  if (line->count >= MAX_HELD) {
    return 0;
  }
  if (h == NULL) {  /* the publisher's own message: a serialized snapshot */
    h = calloc(1, sizeof *h);
    if (h == NULL ||
      fp_serialized_copy(&h->message, p->type_support, p->ros_message, p->serialized) !=
      RMW_RET_OK)
    {
      free(h);
      return 0;
    }
    h->seq = item->seq;
  }
  h->due = line->passed + (uint64_t)fault->hold;
  if (line->type_support == NULL) {
    snprintf(line->topic, sizeof line->topic, "%s", p->topic);
    snprintf(line->node, sizeof line->node, "%s", p->node);
    line->type_support = p->type_support;
    atomic_fetch_add(&lines_holding, 1);
  }
  append(line, h);
  return 1;
}

/* One reorder fault (under the table's lock): each item that has passed the faults
 * before it passes this one, as ReorderStage.on_publish's _pass (a chosen one is held;
 * an item that passes releases the held ones due right after it). */
static int visit(struct fp_fault * fault, int slot, void * context)
{
  struct passing * p = context;
  int ok = 0;
  uint64_t base = fp_publisher_base(fault, slot, "reorder", p->identity, p->bases, p->serials,
      &ok);
  struct item out[MAX_HELD + 1];
  int kept = 0;
  if (p->visited_count < FP_MAX_FAULTS) {
    p->visited[p->visited_count++] = fault->serial;
  }
  pthread_mutex_lock(&lines_lock);
  for (int i = 0; i < p->count; ++i) {
    struct item * item = &p->items[i];
    int chosen = fp_chooses(base, item->seq, fault->threshold, fault->all);
    struct line * line = fp_keyed_find(&lines, fault->serial, p->publisher, sizeof *line,
        chosen);
    fault->seen += 1;
    if (chosen && line != NULL && hold_back(line, fault, p, item)) {
      fault->reordered += 1;
      p->reordered = 1;
      continue;
    }
    if (chosen) {
      fault->overflowed += 1;
    }
    if (kept <= MAX_HELD) {
      out[kept++] = *item;
    }
    if (line != NULL && line->head != NULL) {
      line->passed += 1;
      while (line->head != NULL && line->head->due <= line->passed && kept <= MAX_HELD) {
        struct held * h = line->head;
        line->head = h->next;
        line->tail = line->head != NULL ? line->tail : NULL;
        line->count -= 1;
        h->next = NULL;
        out[kept++] = (struct item){h, h->seq};
        p->reordered = 1;
      }
    }
  }
  pthread_mutex_unlock(&lines_lock);
  memcpy(p->items, out, (size_t)kept * sizeof out[0]);
  p->count = kept;
  return 0;
}

static void pass_orphans(const struct passing * p, fp_pass_on pass_on, void * context);

int fp_reorder_publish(const rmw_publisher_t * publisher, const char * topic, const char * node,
  const char * identity, uint64_t seq, uint64_t * bases, uint64_t * serials,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized, fp_pass_on pass_on, void * context)
{
  static _Thread_local struct passing p;  /* large: per publishing thread, not on its stack */
  p = (struct passing){.publisher = publisher, .topic = topic, .node = node,
    .identity = identity, .bases = bases,
    .serials = serials, .type_support = type_support, .ros_message = ros_message,
    .serialized = serialized, .count = 1};
  p.items[0] = (struct item){NULL, seq};
  fp_each_fault(FP_KIND_REORDER, topic, node, visit, &p);
  if (atomic_load(&lines_holding) > 0) {
    pass_orphans(&p, pass_on, context);
  }
  if (!p.reordered) {
    return 0;  /* passed as it is */
  }
  int count = p.count;
  struct item items[MAX_HELD + 1];
  memcpy(items, p.items, (size_t)count * sizeof items[0]);
  for (int i = 0; i < count; ++i) {
    struct held * h = items[i].held;
    if (h == NULL) {
      pass_on(ros_message, serialized, context);
      continue;
    }
    pass_on(NULL, &h->message, context);
    fp_serialized_discard(&h->message);
    free(h);
  }
  return 1;
}

/* How end_lines passes a line's held message on (NULL: discarded). */
typedef void (*held_onward)(const struct line * line, const rmw_serialized_message_t * message,
  fp_pass_on pass_on, void * context);

/* Frees lines (taken off the list), passing what they hold on first, in order. */
static void end_lines(struct fp_keyed * taken, held_onward onward, fp_pass_on pass_on,
  void * context)
{
  while (taken != NULL) {
    struct line * l = (struct line *)taken;
    taken = taken->next;
    while (l->head != NULL) {
      struct held * h = l->head;
      l->head = h->next;
      if (onward != NULL) {
        onward(l, &h->message, pass_on, context);
      }
      fp_serialized_discard(&h->message);
      free(h);
    }
    if (l->type_support != NULL) {
      atomic_fetch_sub(&lines_holding, 1);
    }
    free(l);
  }
}

static int visited(const struct passing * p, uint64_t serial)
{
  for (int i = 0; i < p->visited_count; ++i) {
    if (p->visited[i] == serial) {
      return 1;
    }
  }
  return 0;
}

/* A publishing thread's: through its own stages after reorder. */
static void through_pass_on(const struct line * line, const rmw_serialized_message_t * message,
  fp_pass_on pass_on, void * context)
{
  (void)line;
  pass_on(NULL, message, context);
}

/* The publisher's lines whose fault left the table before the exit took them (the fault
 * is gone, its removal not run yet) go on before its message, in the list's order. */
static void pass_orphans(const struct passing * p, fp_pass_on pass_on, void * context)
{
  struct fp_keyed * taken = NULL;
  struct fp_keyed ** last = &taken;
  pthread_mutex_lock(&lines_lock);
  for (struct fp_keyed ** at = &lines; *at != NULL; ) {
    struct fp_keyed * k = *at;
    if (k->publisher == p->publisher && !visited(p, k->fault_serial)) {
      *at = k->next;
      k->next = NULL;
      *last = k;
      last = &k->next;
    } else {
      at = &k->next;
    }
  }
  pthread_mutex_unlock(&lines_lock);
  end_lines(taken, through_pass_on, pass_on, context);
}

/* The exit's (under delay's lock): through delay, else to the middleware now. */
static void through_delay(const struct line * line, const rmw_serialized_message_t * message,
  fp_pass_on pass_on, void * context)
{
  (void)pass_on; (void)context;
  if (!fp_delay_publish_in_release(line->key.publisher, line->topic, line->node,
    line->type_support, message))
  {
    (void)fp_real.rmw_publish_serialized_message(line->key.publisher, message, NULL);
  }
}

/* Under delay's lock, so a publisher's destruction (fp_delay_forget) waits for it. */
static void exit_lines(void * context)
{
  const struct fp_fault * fault = context;
  pthread_mutex_lock(&lines_lock);
  struct fp_keyed * taken = fp_keyed_take(&lines, fault->serial, NULL);
  pthread_mutex_unlock(&lines_lock);
  end_lines(taken, through_delay, NULL, NULL);
}

void fp_reorder_removed(const struct fp_fault * fault)
{
  if (fault->kind == FP_KIND_REORDER) {
    fp_delay_locked(exit_lines, (void *)fault);
  }
}

void fp_reorder_forget(const rmw_publisher_t * publisher)
{
  pthread_mutex_lock(&lines_lock);
  struct fp_keyed * taken = fp_keyed_take(&lines, 0, publisher);
  pthread_mutex_unlock(&lines_lock);
  end_lines(taken, NULL, NULL, NULL);
}

/* values: <rate> <hold> <seed> <salt>; hold's bounds are the rulebook's (rules.MAX_HOLD). */
const char * fp_reorder_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  long long hold = 0;
  if (!fp_parse_integer(values[1], &hold) || hold < 1 || hold > 1000) {
    return "hold must be an integer in [1, 1000]";
  }
  struct fp_fault f = {.kind = FP_KIND_REORDER, .hold = (int)hold};
  return fp_install_seeded(&f, id, topic, nodes,
           (struct fp_seeded_words){values[0], values[2], values[3]},
           variant == FP_AT_SUBSCRIBERS ? FP_KIND_REORDER_RECEIVED : FP_KIND_NONE, "reorder",
           NULL);
}
