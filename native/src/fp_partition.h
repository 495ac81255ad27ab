/* Partitions (partition.c): the topic edges from the nodes of one side to the nodes of
 * the other are cut at the subscriber, by the publisher GID of each message taken. */
#ifndef FP_PARTITION_H_
#define FP_PARTITION_H_

#include <stddef.h>

#include <rmw/rmw.h>

/* Installs (or replaces, same id) a partition between side_a and side_b (comma-separated
 * fully-qualified node names) cutting direction "both", "a_to_b" or "b_to_a"; 0, or -1
 * when the table is full or an argument does not fit. */
int fp_partition_install(const char * id, const char * direction, const char * side_a,
  const char * side_b);

/* Removes partition id; 1 if it was installed. Its last counters go to counters, in
 * fp_describe_counters's form ("id:seen:cut:0:0:0:0:0"). */
int fp_partition_remove(const char * id, char * counters, size_t size);
/* Removes every partition (the fail-safe); the number removed. */
int fp_partition_clear(void);
/* Appends "id:seen:cut:0:0:0:0:0" of every partition to out (size bytes; after a space when out
 * is not empty); the length of out. */
size_t fp_partition_describe(char * out, size_t size);
/* One partition's counter word into out ("" if no such partition): 1 if there is one. */
int fp_partition_counters(const char * id, char * out, size_t size);
/* The number of installed partitions (the take path's fast test). */
int fp_partition_active(void);

/* The relay's word: process pid on rmw_faultplane (this host) hosts nodes ("/a,/b"; ""
 * none yet); NULL: it is gone. 0, or -1 when the table is full. */
int fp_partition_peer(long pid, const char * nodes);

/* This host's id in Fast DDS GIDs (bytes 2-3), as the relay told. */
void fp_partition_host(unsigned first, unsigned second);
/* A publisher of this process: the first one tells this host's id (and the relay). */
void fp_partition_publisher_created(const rmw_publisher_t * publisher);

/* 1 if a message that node_name's subscription on topic took from the publisher gid
 * crosses an installed partition (it is counted "cut"). node: the subscription's node,
 * for the graph queries that map a GID to its node. */
int fp_partition_cuts(const rmw_node_t * node, const char * node_name, const char * topic,
  const rmw_gid_t * gid);

/* As fp_partition_cuts, for a request node_name's server took (services.c): its client is
 * the one whose reply reader is reader_guid (rmw_fastrtps puts that GUID in the request's
 * header), a subscription of reader_topic, the DDS topic the graph lists
 * ("rr/<service>Reply"). */
int fp_partition_cuts_client(const rmw_node_t * node, const char * node_name,
  const char * reader_topic, const uint8_t * reader_guid);

/* 1 if a call node_name took from one of writer_topic's publishers (a client's response:
 * the servers' "rr/<service>Reply" writers) crosses an installed partition from every
 * one of them (counted "cut"): the response header does not name its server's writer
 * (rmw_fastrtps leaves it unset), so a client's response is cut when all the service's
 * servers are across; a server on the shim cuts its own (fp_partition_cuts_response). */
int fp_partition_cuts_from_all(const rmw_node_t * node, const char * node_name,
  const char * writer_topic);

/* 1 if the response node_name's server sends to the client whose reply reader is
 * reader_guid (the request's header, as fp_partition_cuts_client; reader_topic
 * "rr/<service>Reply") crosses an installed partition (counted seen and "cut"): cut
 * where it is sent, since the client's take cannot tell which server answered. */
int fp_partition_cuts_response(const rmw_node_t * node, const char * node_name,
  const char * reader_topic, const uint8_t * reader_guid);

#endif  /* FP_PARTITION_H_ */
