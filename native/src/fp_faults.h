/* The shim's fault table: the faults installed in this process, by topic. */
#ifndef FP_FAULTS_H_
#define FP_FAULTS_H_

#include <stddef.h>
#include <stdint.h>

#define FP_MAX_FAULTS 64
#define FP_ID_SIZE 64
#define FP_NAME_SIZE 256
#define FP_NODES_SIZE 1024

enum fp_kind { FP_KIND_NONE = 0, FP_KIND_DROP = 1 };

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
  uint64_t seen;
  uint64_t dropped;
};

/* Installs (or replaces, same id) a drop of topic's messages at rate; 0, or -1 when the
 * table is full or an argument does not fit. nodes: comma-separated fully-qualified node
 * names the fault applies to, NULL or "*" for every node. */
int fp_install_drop(const char * id, const char * topic, double rate, long long seed,
  long long salt, const char * nodes);
/* Removes a fault; 1 if it was installed. Its last counters go to seen/dropped. */
int fp_remove_fault(const char * id, uint64_t * seen, uint64_t * dropped);
/* Removes every fault (the fail-safe); the number removed. */
int fp_clear_faults(void);
/* The counters of an installed fault; 0 if it is not installed. */
int fp_fault_counters(const char * id, uint64_t * seen, uint64_t * dropped);

/* Writes "id:seen:dropped" of every installed fault, space-separated, into out (size
 * bytes); the number of bytes written (what fits). */
size_t fp_describe_counters(char * out, size_t size);

/* 1 if message seq of publisher identity (of node) on topic is dropped by an installed fault
 * (counted once, by the first fault that chooses it). bases/serials: the publisher's
 * cache of its draw keys, FP_MAX_FAULTS each. */
int fp_drop_decision(const char * topic, const char * node, const char * identity, uint64_t seq,
  uint64_t * bases, uint64_t * serials);

/* The number of installed faults (the publish path's fast test). */
int fp_active_faults(void);

#endif  /* FP_FAULTS_H_ */
