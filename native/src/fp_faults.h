/* The shim's fault table: the faults installed in this process, by topic. */
#ifndef FP_FAULTS_H_
#define FP_FAULTS_H_

#include <stddef.h>
#include <stdint.h>

#define FP_MAX_FAULTS 64
#define FP_ID_SIZE 64
#define FP_NAME_SIZE 256
#define FP_NODES_SIZE 1024

#include "fp_burst.h"
#include "fp_schedule.h"

enum fp_kind { FP_KIND_NONE = 0, FP_KIND_DROP = 1, FP_KIND_DELAY = 2, FP_KIND_DROP_RECEIVED = 3,
  FP_KIND_DUPLICATE = 4, FP_KIND_REORDER = 5, FP_KIND_LIMIT_RATE = 6,
  FP_KIND_LIMIT_BANDWIDTH = 7, FP_KIND_FIELDS = 8, FP_KIND_FIELDS_RECEIVED = 9,
  FP_KIND_DROP_REQUESTS = 10, FP_KIND_DELAY_RESPONSES = 11, FP_KIND_DROP_REQUESTS_SENT = 12,
  /* at the subscriptions (subscriber_chain.c) */
  FP_KIND_DELAY_RECEIVED = 13, FP_KIND_DUPLICATE_RECEIVED = 14, FP_KIND_REORDER_RECEIVED = 15,
  FP_KIND_LIMIT_RATE_RECEIVED = 16, FP_KIND_LIMIT_BANDWIDTH_RECEIVED = 17 };

/* corrupt_fields: at most this many on one topic (the rulebook's max_per_topic). */
#define FP_MAX_FIELD_FAULTS 4
struct fp_field_edits;

/* One installed fault. serial: unique per install, so a publisher's cached base (the
 * seeded draw's key) is never that of an earlier fault in the same slot. */
struct fp_fault {
  enum fp_kind kind;
  uint64_t serial;
  char id[FP_ID_SIZE];
  char topic[FP_NAME_SIZE];
  char nodes[FP_NODES_SIZE];  /* ",node,node," the nodes it applies to; "" all */
  long long seed;
  long long salt;
  uint64_t threshold;
  int all;
  uint64_t base_received;  /* drop at a subscriber: the draws' key ("rx" identity) */
  int64_t since_ns;        /* drop at a subscriber: installed at (wall time) */
  double ms;         /* delay: the hold, and its jitter (ms ± jitter_ms / 2) */
  double jitter_ms;
  double max_drain_ms;  /* delay_responses: its exit's drain ends within it */
  struct fp_burst chain;  /* drop with bursts (burst.c) */
  int bursty;
  int hold;  /* reorder: how many messages a held one waits behind */
  double hz;  /* limit_rate */
  double bytes_per_s;  /* limit_bandwidth, and its FIFO's bound */
  int queue;
  uint64_t seen;
  uint64_t dropped;
  uint64_t delayed;
  uint64_t overflowed;
  uint64_t duplicated;
  uint64_t reordered;
  struct fp_field_edits * fields;  /* corrupt_fields: its edits (owned) */
  uint64_t mutated;
  /* A scheduled value (fp_schedule.h; owned): set_value puts the value in force into the
   * kind's field before each use, counted from origin_ns (wall time; 0: not started). */
  struct fp_schedule * schedule;
  void (*set_value)(struct fp_fault * fault, double value);
  int64_t origin_ns;
};

/* 1 if a message taken by node on topic (its source timestamp and publication sequence
 * number) is dropped; a message published before a fault's installation passes it. */
int fp_drop_received(const char * topic, const char * node, int64_t source_timestamp,
  uint64_t publication_seq);

/* Installs (or replaces, same id) a delay of topic's messages by ms ± jitter_ms / 2
 * (nested delays add); 0, or -1 when the table is full or an argument does not fit.
 * nodes: comma-separated fully-qualified node names the fault applies to, NULL or "*"
 * for every node. */
int fp_install_delay(const char * id, const char * topic, double ms, double jitter_ms,
  const char * nodes);

/* The total hold (ms) of the delays on topic that apply to node, counted as seen by each,
 * and "delayed" (held) or "overflowed" (the line was full) by each after the hold was
 * tried; -1 when no delay applies. Call fp_delay_counted after the hold. */
double fp_delay_hold_ms(const char * topic, const char * node, double (*draw)(double));
void fp_delay_counted(const char * topic, const char * node, int held);

/* Installs (or replaces) field edits (corrupt_fields) of topic's messages at this
 * process's publishers (received: at its subscriptions, the subscriber placement), their
 * noise drawn from seed; as fp_install_delay otherwise. */
int fp_install_fields(const char * id, const char * topic, long long seed, const char * nodes,
  const struct fp_field_edits * edits, int received);

/* The message a field fault's draws are keyed on: at a publisher (received 0) message seq
 * of publisher identity; at a subscription (received 1) what every subscriber sees of it,
 * its source timestamp and publication sequence number (seq). */
struct fp_message_key {
  int received;
  const char * identity;
  uint64_t seq;
  int64_t source_timestamp;
};

/* Copies the edits of the field faults on topic that apply to node, at key's side, into
 * out (at most FP_MAX_FIELD_FAULTS), each with its message key in keys (counted seen and
 * mutated); the number copied. A received message published before a fault's
 * installation passes it. */
size_t fp_fields_applying(const char * topic, const char * node,
  const struct fp_message_key * key, struct fp_field_edits * out, uint64_t * keys);

/* Removes a fault; 1 if it was installed. Its last counters go to counters (as
 * fp_describe_counters writes them). */
int fp_remove_fault(const char * id, char * counters, size_t size);
/* Removes every fault (the fail-safe); the number removed. */
int fp_clear_faults(void);

/* Installs proto (its kind and its kind's fields set) as fault id on topic, in id's slot
 * or a new one: the install of every kind (a kind's own file fills in proto). 0, or -1
 * when the table is full or a name does not fit. */
int fp_install_fault(struct fp_fault * proto, const char * id, const char * topic,
  const char * nodes);

/* The end of a kind's install: installed is fp_install_fault's result. NULL once fault id
 * follows schedule (NULL: a constant) through set_value, or "fault table full"; schedule
 * is the fault's, or freed. */
const char * fp_follow_schedule(int installed, const char * id, struct fp_schedule * schedule,
  void (*set_value)(struct fp_fault * fault, double value));

/* A seeded kind's set_value: the rate's threshold (drop, duplicate, reorder). */
void fp_set_rate(struct fp_fault * fault, double rate);

/* A seeded choice's words on a control line (fp_parse_scheduled_choice's): the rate (a
 * number or a schedule), the seed and the salt. */
struct fp_seeded_words {
  const char * rate;
  const char * seed;
  const char * salt;
};

/* The install of a seeded kind (drop, duplicate, reorder, drop_requests): words parsed
 * into proto (its kind and the kind's own fields set by the caller), made the subscriber
 * placement's received_kind with stream's draws (fp_received_fault) unless received_kind
 * is FP_KIND_NONE, then installed as fault id, its rate following its schedule. check
 * (NULL: none) may refuse the fault once its words parsed: its refusal is returned. NULL,
 * or the refusal (nothing installed). */
const char * fp_install_seeded(struct fp_fault * proto, const char * id, const char * topic,
  const char * nodes, struct fp_seeded_words words, enum fp_kind received_kind,
  const char * stream, const char * (*check)(const char * topic));

/* Fault id's schedule counts from wall time origin_ns (the relay's "start" line, the
 * coordinator's entry barrier); 1 if id is installed. */
int fp_start_schedule(const char * id, int64_t origin_ns);

/* Calls visit(fault, slot, context) under the table's lock for each installed fault of
 * kind on topic that applies to node, in slot order, until visit returns nonzero (that
 * value is returned; 0 otherwise). A kind's stage reads and counts its faults so. */
/* 1 if a fault of kind is installed on topic, for any node. */
int fp_kind_open(enum fp_kind kind, const char * topic);

int fp_each_fault(enum fp_kind kind, const char * topic, const char * node,
  int (*visit)(struct fp_fault * fault, int slot, void * context), void * context);

/* A publisher's word for the fault in slot: bases/serials (FP_MAX_FAULTS each, the
 * publisher's) hold one word per slot, a seeded kind's draw base or limit_rate's next due
 * time, reset to 0 (*fresh 1) when the slot's fault is not the one it was kept for.
 * Under the table's lock. */
uint64_t * fp_publisher_word(const struct fp_fault * fault, int slot, uint64_t * bases,
  uint64_t * serials, int * fresh);

/* The base of a publisher's draws for fault (in slot) and stream ("" for drop), cached
 * as its word (fp_publisher_word). 0 and *ok 0 if the key does not fit. */
uint64_t fp_publisher_base(const struct fp_fault * fault, int slot, const char * stream,
  const char * identity, uint64_t * bases, uint64_t * serials, int * ok);

/* The wall clock (ns): a subscriber-placed fault passes what was published before it. */
int64_t fp_wall_ns(void);

/* Called (without the table's lock) with the last state of every fault removed, one by
 * one or by the fail-safe: a kind that holds messages releases them (reorder.c). */
void fp_fault_removed(const struct fp_fault * fault);

/* Writes "id:seen:dropped:delayed:overflowed:duplicated:reordered:mutated" of every installed fault, space-separated, into out (size
 * bytes); the number of bytes written (what fits). */
size_t fp_describe_counters(char * out, size_t size);
/* One fault's counter word into out ("" if no such fault): 1 if it is in the table. */
int fp_fault_counters(const char * id, char * out, size_t size);

/* The counters of one fault on the control line, in relay.SHIM_COUNTERS's order. */
#define FP_COUNTERS 7
/* Appends "id:v0:...:v6" to out (size bytes, NUL-terminated, *used of them taken), after a
 * space unless it is the first; 1 and *used moved on, or 0 (out as it was) if it does not
 * fit. Every table's counters are written so (faults, partitions). */
__attribute__((visibility("default"))) int fp_append_counters(char * out, size_t size,
  size_t * used, const char * id,
  const uint64_t values[FP_COUNTERS]);

/* 1 if message seq of publisher identity (of node) on topic is dropped by an installed fault
 * (counted once, by the first fault that chooses it). bases/serials: the publisher's
 * cache of its draw keys, FP_MAX_FAULTS each. */
int fp_drop_decision(const char * topic, const char * node, const char * identity, uint64_t seq,
  uint64_t * bases, uint64_t * serials);

/* The number of installed faults (the publish path's fast test). */
int fp_active_faults(void);

#endif  /* FP_FAULTS_H_ */
