/* delay in a native process: messages serialized at publish, held per topic in FIFO
 * order (a message is due no earlier than the one before it on its topic, so jitter never
 * reorders), and republished serialized by one scheduler thread per process, as the
 * Python agent's DelayScheduler. A topic holds at most FP_MAX_IN_FLIGHT messages (the
 * Python agent's MAX_IN_FLIGHT); past that a message is dropped and counted overflowed.
 * While a topic has messages held, new ones queue behind them even once its delays are
 * gone, so removing a delay never reorders; the fail-safe releases the backlog at once. */
#define _GNU_SOURCE
#include <pthread.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <rcutils/allocator.h>
#include <rcutils/error_handling.h>
#include <rmw/serialized_message.h>

#include "fp_delay.h"
#include "fp_faults.h"
#include "fp_forward.h"
#include "fp_kinds.h"
#include "fp_parse.h"
#include "fp_publish_work.h"
#include "fp_received.h"
#include "fp_schedule.h"
#include "fp_serialized.h"

#define FP_MAX_IN_FLIGHT 1024

struct held {
  const rmw_publisher_t * publisher;  /* NULL for a held call (fp_delay_call_after) */
  const void * endpoint;              /* a held call's endpoint (its service) */
  void (*release)(void * context);    /* a held call: run when due, or */
  void (*drop)(void * context);       /* when its endpoint goes */
  void * context;
  uint64_t owner;  /* a held call's: the fault ahead of delay that held it (0: none) */
  char topic[FP_NAME_SIZE];
  double due;  /* CLOCK_MONOTONIC seconds */
  double held_at;  /* a held call's: when it was held (its line's drain paces by it) */
  rmw_serialized_message_t message;
  struct held * next;
};

/* Every held message of the process, by due time (FIFO among equal ones). */
static struct held * queue_head;
/* How many messages the line holds (changed under queue_lock; read without it by the
 * publish path's stages, fp_delay_holding; its idle test reads fp_publish_work). */
static atomic_int holding;

/* Every change of holding goes here: the publish path's idle word counts the same. */
static void count_held(int n)
{
  atomic_fetch_add(&holding, n);
  fp_publish_work_add(n);
}

static pthread_mutex_t queue_lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t queue_cond;
static pthread_once_t scheduler_once = PTHREAD_ONCE_INIT;
static uint64_t rng_state;

static void discard(rmw_serialized_message_t * message)
{
  fp_serialized_discard(message);
}

static double monotonic_now(void)
{
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (double)now.tv_sec + (double)now.tv_nsec / 1e9;
}

static void absolute(double due, struct timespec * out)
{
  out->tv_sec = (time_t)due;
  out->tv_nsec = (long)((due - (double)out->tv_sec) * 1e9);
}

/* uniform in [-jitter/2, jitter/2] (xorshift64*; under queue_lock) */
static double jitter_draw(double jitter_ms)
{
  rng_state ^= rng_state >> 12;
  rng_state ^= rng_state << 25;
  rng_state ^= rng_state >> 27;
  double unit = (double)((rng_state * 0x2545F4914F6CDD1DULL) >> 11) / 9007199254740992.0;
  return (unit - 0.5) * jitter_ms;
}

static void * run_scheduler(void * arg)
{
  (void)arg;
  pthread_mutex_lock(&queue_lock);
  for (;;) {
    if (queue_head == NULL) {
      pthread_cond_wait(&queue_cond, &queue_lock);
      continue;
    }
    double now = monotonic_now();
    if (queue_head->due > now) {
      struct timespec until;
      absolute(queue_head->due, &until);
      pthread_cond_timedwait(&queue_cond, &queue_lock, &until);
      continue;
    }
    struct held * due = queue_head;
    queue_head = due->next;
    /* Published (or called) under the lock: a publisher's destruction (fp_delay_forget,
     * fp_delay_forget_endpoint) waits for it, so nothing held outlives its endpoint. */
    if (due->release != NULL) {
      due->release(due->context);
    } else {
      (void)fp_real.rmw_publish_serialized_message(due->publisher, &due->message, NULL);
      discard(&due->message);
    }
    free(due);
    count_held(-1);
  }
  return NULL;
}

static void start_scheduler(void)
{
  pthread_condattr_t attr;
  pthread_condattr_init(&attr);
  pthread_condattr_setclock(&attr, CLOCK_MONOTONIC);
  pthread_cond_init(&queue_cond, &attr);
  rng_state = (uint64_t)time(NULL) * 0x9E3779B97F4A7C15ULL | 1;
  pthread_t thread;
  if (pthread_create(&thread, NULL, run_scheduler, NULL) == 0) {
    pthread_detach(thread);
  }
}

/* The last held message of topic, and how many it holds (under queue_lock). */
static struct held * last_of(const char * topic, int * count)
{
  struct held * last = NULL;
  *count = 0;
  for (struct held * h = queue_head; h != NULL; h = h->next) {
    if (strcmp(h->topic, topic) == 0) {
      last = h;
      ++*count;
    }
  }
  return last;
}

static double draw_locked(double jitter_ms)
{
  return jitter_draw(jitter_ms);
}

/* Inserts h by due time, after every message due at the same time or earlier. */
static void insert(struct held * h)
{
  struct held ** at = &queue_head;
  while (*at != NULL && (*at)->due <= h->due) {
    at = &(*at)->next;
  }
  h->next = *at;
  *at = h;
}

/* fp_delay_publish's work, under queue_lock; *counted: 1 held, 0 overflowed, -1 no delay
 * counts it (fp_delay_counted, which the caller runs). */
static int publish_locked(const rmw_publisher_t * publisher, const char * topic,
  const char * node, const rosidl_message_type_support_t * type_support,
  const void * ros_message, const rmw_serialized_message_t * serialized, int * counted)
{
  double hold_ms = fp_delay_hold_ms(topic, node, draw_locked);
  int count = 0;
  struct held * last = last_of(topic, &count);
  *counted = -1;
  if (hold_ms < 0.0 && last == NULL) {
    return FP_DELAY_PASSED;  /* not delayed, nothing held before it: publish now */
  }
  if (count >= FP_MAX_IN_FLIGHT) {
    *counted = hold_ms >= 0.0 ? 0 : -1;
    return FP_DELAY_FULL;  /* dropped: the line is full */
  }
  struct held * h = calloc(1, sizeof *h);
  if (h == NULL ||
    fp_serialized_copy(&h->message, type_support, ros_message, serialized) != RMW_RET_OK)
  {
    free(h);
    return FP_DELAY_PASSED;  /* no memory, or not serializable: unfaulted rather than lost */
  }
  h->publisher = publisher;
  snprintf(h->topic, sizeof h->topic, "%s", topic);
  h->due = monotonic_now() + (hold_ms > 0.0 ? hold_ms / 1000.0 : 0.0);
  if (last != NULL && last->due > h->due) {
    h->due = last->due;  /* FIFO on the topic: never before the one held before it */
  }
  insert(h);
  count_held(1);
  pthread_cond_signal(&queue_cond);
  *counted = hold_ms >= 0.0 ? 1 : -1;
  return FP_DELAY_HELD;
}

int fp_delay_publish(const rmw_publisher_t * publisher, const char * topic, const char * node,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  pthread_once(&scheduler_once, start_scheduler);
  int counted = -1;
  pthread_mutex_lock(&queue_lock);
  int verdict = publish_locked(publisher, topic, node, type_support, ros_message, serialized,
      &counted);
  pthread_mutex_unlock(&queue_lock);
  if (counted >= 0) {
    fp_delay_counted(topic, node, counted);
  }
  return verdict != FP_DELAY_PASSED;
}

int fp_delay_publish_in_release(const rmw_publisher_t * publisher, const char * topic,
  const char * node, const rosidl_message_type_support_t * type_support,
  const rmw_serialized_message_t * serialized)
{
  int counted = -1;
  int verdict = publish_locked(publisher, topic, node, type_support, NULL, serialized,
      &counted);
  if (counted >= 0) {
    fp_delay_counted(topic, node, counted);  /* the table's lock after queue_lock, as above */
  }
  return verdict != FP_DELAY_PASSED;
}

void fp_delay_locked(void (*work)(void * context), void * context)
{
  pthread_once(&scheduler_once, start_scheduler);
  pthread_mutex_lock(&queue_lock);
  work(context);
  pthread_mutex_unlock(&queue_lock);
}

int fp_delay_holding(void)
{
  return atomic_load_explicit(&holding, memory_order_relaxed) > 0;
}

void fp_delay_forget(const rmw_publisher_t * publisher)
{
  pthread_mutex_lock(&queue_lock);
  for (struct held ** at = &queue_head; *at != NULL; ) {
    if ((*at)->publisher == publisher) {
      struct held * gone = *at;
      *at = gone->next;
      discard(&gone->message);
      free(gone);
      count_held(-1);
    } else {
      at = &(*at)->next;
    }
  }
  pthread_mutex_unlock(&queue_lock);
}

void fp_delay_release_all(void)
{
  pthread_mutex_lock(&queue_lock);
  double now = monotonic_now();
  for (struct held * h = queue_head; h != NULL; h = h->next) {
    h->due = now;  /* in order, at once */
  }
  if (queue_head != NULL) {
    pthread_cond_signal(&queue_cond);
  }
  pthread_mutex_unlock(&queue_lock);
}

/* Inserts again, by their new due times, the held messages taken out of the queue onto
 * moved (last taken first): the earliest taken goes in first, so equal dues keep FIFO
 * (under queue_lock). */
static void insert_moved(struct held * moved)
{
  struct held * in_order = NULL;
  while (moved != NULL) {
    struct held * h = moved;
    moved = h->next;
    h->next = in_order;
    in_order = h;
  }
  while (in_order != NULL) {
    struct held * h = in_order;
    in_order = h->next;
    insert(h);
  }
}

void fp_delay_release_owner(uint64_t owner)
{
  pthread_mutex_lock(&queue_lock);
  double now = monotonic_now();
  struct held * moved = NULL;
  /* Due now, but never before the message held before it on its topic (FIFO); moved
   * out and inserted again, in order, by their new due times. */
  for (struct held ** at = &queue_head; *at != NULL; ) {
    struct held * h = *at;
    if (h->owner != owner) {
      at = &h->next;
      continue;
    }
    double floor = now;
    for (struct held * before = queue_head; before != h; before = before->next) {
      if (strcmp(before->topic, h->topic) == 0 && before->due > floor) {
        floor = before->due;
      }
    }
    for (struct held * before = moved; before != NULL; before = before->next) {
      if (strcmp(before->topic, h->topic) == 0 && before->due > floor) {
        floor = before->due;
      }
    }
    h->due = floor < h->due ? floor : h->due;
    h->owner = 0;
    *at = h->next;
    h->next = moved;
    moved = h;
  }
  insert_moved(moved);
  pthread_cond_signal(&queue_cond);
  pthread_mutex_unlock(&queue_lock);
}

static void set_ms(struct fp_fault * fault, double ms)
{
  fault->ms = ms;
}

/* values: <ms> <jitter_ms>, each in [0, 60000], the jitter at most twice the hold; for
 * delay_responses then <max_drain_ms>, in [0, 5000] */
const char * fp_delay_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  static const char bounds[] =
    "ms and jitter_ms must be numbers in [0, 60000], jitter_ms at most 2 * ms";
  double ms = 0.0, jitter = 0.0;
  struct fp_schedule * schedule = NULL;
  if (!fp_parse_number(values[1], 0.0, 60000.0, &jitter)) {
    return bounds;
  }
  const char * refused = fp_parse_value(id, values[0], 0.0, 60000.0, 0, bounds, &ms, &schedule);
  if (refused != NULL) {
    return refused;
  }
  if (jitter > 2 * (schedule != NULL ? fp_schedule_lowest(schedule) : ms)) {
    free(schedule);
    return bounds;  /* the hold would go below 0 at the schedule's lowest (rules) */
  }
  if (variant == FP_DELAY_RESPONSES) {  /* delay_responses: topic is the service */
    double max_drain_ms = 0.0;
    if (!fp_parse_number(values[2], 0.0, 5000.0, &max_drain_ms)) {  /* rules' bounds */
      free(schedule);
      return "max_drain_ms must be a number in [0, 5000]";
    }
    struct fp_fault f = {.kind = FP_KIND_DELAY_RESPONSES, .ms = ms, .jitter_ms = jitter,
      .max_drain_ms = max_drain_ms};
    return fp_follow_schedule(fp_install_fault(&f, id, topic, nodes), id, schedule, set_ms);
  }
  if (variant == FP_AT_SUBSCRIBERS) {
    struct fp_fault f = {.kind = FP_KIND_DELAY, .ms = ms, .jitter_ms = jitter};
    if (fp_received_fault(&f, FP_KIND_DELAY_RECEIVED, topic, "") != 0) {
      free(schedule);
      return "the fault's key is too long";
    }
    return fp_follow_schedule(fp_install_fault(&f, id, topic, nodes), id, schedule, set_ms);
  }
  return fp_follow_schedule(fp_install_delay(id, topic, ms, jitter, nodes), id, schedule,
    set_ms);
}

/* Holds a call on line for hold_ms, after what the line holds (under queue_lock). */
static int call_after_locked(const void * endpoint, const char * line, double hold_ms,
  uint64_t owner, void (*release)(void * context), void (*drop)(void * context),
  void * context)
{
  int count = 0;
  struct held * last = last_of(line, &count);
  struct held * h = count < FP_MAX_IN_FLIGHT ? calloc(1, sizeof *h) : NULL;
  if (h == NULL) {
    return FP_DELAY_FULL;
  }
  h->endpoint = endpoint;
  h->release = release;
  h->drop = drop;
  h->context = context;
  h->owner = owner;
  snprintf(h->topic, sizeof h->topic, "%s", line);
  h->held_at = monotonic_now();
  h->due = h->held_at + (hold_ms > 0.0 ? hold_ms / 1000.0 : 0.0);
  if (last != NULL && last->due > h->due) {
    h->due = last->due;  /* FIFO on the line */
  }
  insert(h);
  /* Counted as a held message is (the scheduler's release takes one off for each). */
  count_held(1);
  pthread_cond_signal(&queue_cond);
  return FP_DELAY_HELD;
}

int fp_delay_call_after(const void * endpoint, const char * line, double ms, double jitter_ms,
  void (*release)(void * context), void (*drop)(void * context), void * context)
{
  pthread_once(&scheduler_once, start_scheduler);
  pthread_mutex_lock(&queue_lock);
  double hold_ms = ms + (jitter_ms > 0.0 ? jitter_draw(jitter_ms) : 0.0);
  int verdict = call_after_locked(endpoint, line, hold_ms, 0, release, drop, context);
  pthread_mutex_unlock(&queue_lock);
  return verdict;
}

int fp_delay_call_owned(const void * endpoint, const char * line, double wait_ms,
  uint64_t owner, void (*release)(void * context), void (*drop)(void * context),
  void * context)
{
  pthread_once(&scheduler_once, start_scheduler);
  pthread_mutex_lock(&queue_lock);
  int verdict = call_after_locked(endpoint, line, wait_ms, owner, release, drop, context);
  pthread_mutex_unlock(&queue_lock);
  return verdict;
}

int fp_delay_line_holds(const char * line)
{
  if (!fp_delay_holding()) {
    return 0;
  }
  int count = 0;
  pthread_mutex_lock(&queue_lock);
  (void)last_of(line, &count);
  pthread_mutex_unlock(&queue_lock);
  return count;
}

/* The drain's speed-up, as interceptors/delay.py's _speed: at least 2, enough to shed a
 * backlog of backlog_s within max_drain_s. */
static double drain_speed(double backlog_s, double max_drain_s)
{
  double speed = 1.0 + backlog_s / max_drain_s;
  return speed > 2.0 ? speed : 2.0;
}

int fp_delay_drain_line(const char * line, double max_drain_ms)
{
  pthread_mutex_lock(&queue_lock);
  double now = monotonic_now();
  double first_held = now;
  int count = 0;
  for (struct held * h = queue_head; h != NULL; h = h->next) {
    if (h->release != NULL && strcmp(h->topic, line) == 0) {
      first_held = h->held_at < first_held ? h->held_at : first_held;
      ++count;
    }
  }
  double speed = max_drain_ms > 0.0 ? drain_speed(now - first_held, max_drain_ms / 1000.0) : 0.0;
  struct held * moved = NULL;
  for (struct held ** at = &queue_head; *at != NULL; ) {
    struct held * h = *at;
    if (h->release == NULL || strcmp(h->topic, line) != 0) {
      at = &h->next;
      continue;
    }
    /* Its place on the pace (DelayLine.close), never later than it was due. */
    double paced = speed > 0.0 ? now + (h->held_at - first_held) / speed : now;
    h->due = paced < h->due ? paced : h->due;
    *at = h->next;
    h->next = moved;
    moved = h;
  }
  insert_moved(moved);
  pthread_cond_signal(&queue_cond);
  pthread_mutex_unlock(&queue_lock);
  return count;
}

void fp_delay_forget_endpoint(const void * endpoint)
{
  pthread_mutex_lock(&queue_lock);
  for (struct held ** at = &queue_head; *at != NULL; ) {
    if ((*at)->release != NULL && (*at)->endpoint == endpoint) {
      struct held * gone = *at;
      *at = gone->next;
      gone->drop(gone->context);
      free(gone);
      count_held(-1);
    } else {
      at = &(*at)->next;
    }
  }
  pthread_mutex_unlock(&queue_lock);
}
