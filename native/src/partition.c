/* See fp_partition.h. A partition names two sets of nodes and a direction; it acts at the
 * subscriptions of the receiving side's nodes in this process: a message taken there is
 * cut when its publisher (message_info.publisher_gid) belongs to a node of the other side.
 *
 * GIDs are mapped to nodes from this process's own graph queries
 * (rmw_get_publishers_info_by_topic, on the subscription's node), cached: a GID names one
 * endpoint for its whole life, so an entry never goes stale, and a publisher that appears
 * while the partition is open (a respawned node) is a GID the cache does not have yet,
 * which sends the take to the graph again. Its first message may arrive before the graph
 * lists its node (DDS data and the graph's node information travel apart: the latter can
 * lag by seconds). So the take also asks the relay's word: the nodes of every process on
 * rmw_faultplane on this host, by pid ("peer" lines, fp_partition_peer), and Fast DDS
 * writes the low 16 bits of its process id into bytes 4-5 of every GUID prefix. A GID
 * neither knows makes its takes wait, until RESOLVE_WAIT_MS after its first take; still
 * unknown, its messages pass, said once on stderr. One mutex over the tables; the graph is asked
 * without it. */
#include "fp_partition.h"

#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

#include <rmw/error_handling.h>
#include <rmw/topic_endpoint_info_array.h>

#include "fp_control.h"
#include "fp_faults.h"
#include "fp_forward.h"

#define FP_MAX_PARTITIONS 16
#define GID_CACHE_SIZE 512
#define RESOLVE_WAIT_MS 2000
#define RESOLVE_POLL_MS 5
/* A GID the graph did not list: asked again at most this often (its takes pass meanwhile). */
#define UNKNOWN_RETRY_MS 100
/* What the graph (rmw_dds_common) names the node of an endpoint whose participant has not
 * told its nodes yet (a process just started: its data can arrive first). */
#define UNKNOWN_NODE_NAME "_NODE_NAME_UNKNOWN_"
#define MAX_PEERS 256

enum { CUT_A_TO_B = 1, CUT_B_TO_A = 2 };

struct partition {
  int used;
  char id[FP_ID_SIZE];
  unsigned cuts;             /* CUT_A_TO_B | CUT_B_TO_A */
  char side_a[FP_NODES_SIZE];  /* ",node,node," */
  char side_b[FP_NODES_SIZE];
  uint64_t seen;
  uint64_t cut;
};

struct gid_node {
  int used;
  uint8_t gid[RMW_GID_STORAGE_SIZE];
  char node[FP_NAME_SIZE];   /* "" while the graph does not list the GID */
  int64_t retry_at_ms;       /* unknown GIDs: when to ask the graph again */
  int64_t first_seen_ms;     /* when a take first asked about it */
};

/* A process on rmw_faultplane on this host and its nodes, as the relay told. */
struct peer {
  long pid;  /* 0: a free slot */
  char nodes[FP_NODES_SIZE];  /* "/a,/b" */
};

static struct partition table[FP_MAX_PARTITIONS];
static struct peer peers[MAX_PEERS];
static struct gid_node cache[GID_CACHE_SIZE];
static size_t cache_next;  /* the slot replaced when the cache is full (oldest first) */
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static atomic_int active;
static atomic_int said_unresolved;

static int64_t monotonic_ms(void)
{
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (int64_t)now.tv_sec * 1000 + now.tv_nsec / 1000000;
}

static int member(const char * list, const char * node)
{
  char needle[FP_NAME_SIZE + 2];
  snprintf(needle, sizeof needle, ",%s,", node);
  return strstr(list, needle) != NULL;
}

/* Whether node's subscriptions receive across p (it is on a side p cuts into). */
static int receives(const struct partition * p, const char * node)
{
  return ((p->cuts & CUT_A_TO_B) && member(p->side_b, node)) ||
         ((p->cuts & CUT_B_TO_A) && member(p->side_a, node));
}

/* Whether a message from publisher to subscriber crosses p. */
static int crosses(const struct partition * p, const char * subscriber, const char * publisher)
{
  return ((p->cuts & CUT_A_TO_B) && member(p->side_b, subscriber) &&
         member(p->side_a, publisher)) ||
         ((p->cuts & CUT_B_TO_A) && member(p->side_a, subscriber) &&
         member(p->side_b, publisher));
}

static struct partition * find(const char * id)
{
  for (int i = 0; i < FP_MAX_PARTITIONS; ++i) {
    if (table[i].used && strcmp(table[i].id, id) == 0) {
      return &table[i];
    }
  }
  return NULL;
}

int fp_partition_install(const char * id, const char * direction, const char * side_a,
  const char * side_b)
{
  unsigned cuts = strcmp(direction, "both") == 0 ? CUT_A_TO_B | CUT_B_TO_A :
    strcmp(direction, "a_to_b") == 0 ? CUT_A_TO_B :
    strcmp(direction, "b_to_a") == 0 ? CUT_B_TO_A : 0;
  if (cuts == 0 || strlen(id) >= FP_ID_SIZE || strlen(side_a) + 3 > FP_NODES_SIZE ||
    strlen(side_b) + 3 > FP_NODES_SIZE)
  {
    return -1;
  }
  struct partition fresh = {.used = 1, .cuts = cuts};
  snprintf(fresh.id, sizeof fresh.id, "%s", id);
  snprintf(fresh.side_a, sizeof fresh.side_a, ",%s,", side_a);
  snprintf(fresh.side_b, sizeof fresh.side_b, ",%s,", side_b);
  pthread_mutex_lock(&lock);
  struct partition * slot = find(id);
  for (int i = 0; slot == NULL && i < FP_MAX_PARTITIONS; ++i) {
    if (!table[i].used) {
      slot = &table[i];
      atomic_fetch_add(&active, 1);
    }
  }
  if (slot != NULL) {
    *slot = fresh;
  }
  pthread_mutex_unlock(&lock);
  return slot != NULL ? 0 : -1;
}

/* A partition's counters in the fault table's form: "cut" where a drop counts. */
static int describe(const struct partition * p, char * out, size_t size, size_t * used)
{
  const uint64_t values[FP_COUNTERS] = {p->seen, p->cut};
  return fp_append_counters(out, size, used, p->id, values);
}

int fp_partition_remove(const char * id, char * counters, size_t size)
{
  size_t used = 0;
  pthread_mutex_lock(&lock);
  struct partition * p = find(id);
  if (p != NULL) {
    describe(p, counters, size, &used);
    p->used = 0;
    atomic_fetch_sub(&active, 1);
  }
  pthread_mutex_unlock(&lock);
  return p != NULL;
}

int fp_partition_clear(void)
{
  int removed = 0;
  pthread_mutex_lock(&lock);
  for (int i = 0; i < FP_MAX_PARTITIONS; ++i) {
    removed += table[i].used;
    table[i].used = 0;
  }
  atomic_store(&active, 0);
  pthread_mutex_unlock(&lock);
  return removed;
}

size_t fp_partition_describe(char * out, size_t size)
{
  size_t used = strlen(out);
  pthread_mutex_lock(&lock);
  for (int i = 0; i < FP_MAX_PARTITIONS; ++i) {
    if (table[i].used && !describe(&table[i], out, size, &used)) {
      break;
    }
  }
  pthread_mutex_unlock(&lock);
  return used;
}

int fp_partition_counters(const char * id, char * out, size_t size)
{
  size_t used = 0;
  out[0] = '\0';
  pthread_mutex_lock(&lock);
  const struct partition * p = find(id);
  if (p != NULL) {
    describe(p, out, size, &used);
  }
  pthread_mutex_unlock(&lock);
  return p != NULL;
}

int fp_partition_active(void)
{
  return atomic_load_explicit(&active, memory_order_relaxed);
}

/* ------------------------------------------------------------------ GIDs to nodes */

static struct gid_node * cached(const uint8_t * gid)
{
  for (size_t i = 0; i < GID_CACHE_SIZE; ++i) {
    if (cache[i].used && memcmp(cache[i].gid, gid, RMW_GID_STORAGE_SIZE) == 0) {
      return &cache[i];
    }
  }
  return NULL;
}

/* The cache slot of gid (under the lock), new if needed. */
static struct gid_node * cache_slot(const uint8_t * gid)
{
  struct gid_node * entry = cached(gid);
  if (entry == NULL) {
    entry = &cache[cache_next];
    cache_next = (cache_next + 1) % GID_CACHE_SIZE;
    memset(entry, 0, sizeof *entry);
    entry->used = 1;
    memcpy(entry->gid, gid, RMW_GID_STORAGE_SIZE);
    entry->first_seen_ms = monotonic_ms();
  }
  return entry;
}

/* "/ns/name" of an endpoint's node; 0 while the graph does not know it. */
static int endpoint_node(const rmw_topic_endpoint_info_t * info, char * out, size_t size)
{
  if (info->node_name == NULL || strcmp(info->node_name, UNKNOWN_NODE_NAME) == 0) {
    return 0;  /* its participant is known, its nodes not yet */
  }
  const char * ns = info->node_namespace != NULL ? info->node_namespace : "/";
  size_t len = strlen(ns);
  snprintf(out, size, "%s%s%s", ns, (len > 0 && ns[len - 1] == '/') ? "" : "/",
    info->node_name);
  return 1;
}

/* What the graph is asked for: a ROS topic's publishers, or a DDS topic's (a service's
 * "rr/<service>Reply" writers) publishers or subscriptions (its clients' reply readers,
 * whose GUID a request's header carries). */
#define GRAPH_DDS_TOPIC 1
#define GRAPH_READERS 2

/* Asks the graph for topic's endpoints (query: GRAPH_ flags; 0 a ROS topic's publishers);
 * learn(info, name, context) for each whose node it knows, under the lock. */
static int peer_node(const uint8_t * gid, char * out, size_t size);

static void each_publisher(const rmw_node_t * node, const char * topic, int query,
  void (*learn)(const rmw_topic_endpoint_info_t *, const char *, const void *),
  const void * context)
{
  rcutils_allocator_t allocator = rcutils_get_default_allocator();
  rmw_topic_endpoint_info_array_t infos = rmw_get_zero_initialized_topic_endpoint_info_array();
  if (((query & GRAPH_READERS) ? fp_real.rmw_get_subscriptions_info_by_topic :
    fp_real.rmw_get_publishers_info_by_topic)(node, &allocator, topic,
    (query & GRAPH_DDS_TOPIC) != 0, &infos) !=
    RMW_RET_OK)
  {
    rmw_reset_error();
    return;
  }
  char name[FP_NAME_SIZE];
  pthread_mutex_lock(&lock);
  for (size_t i = 0; i < infos.size; ++i) {
    /* a node the graph does not name yet: the relay's word, by the GID's pid */
    if (endpoint_node(&infos.info_array[i], name, sizeof name) ||
      peer_node(infos.info_array[i].endpoint_gid, name, sizeof name))
    {
      learn(&infos.info_array[i], name, context);
    }
  }
  pthread_mutex_unlock(&lock);
  if (rmw_topic_endpoint_info_array_fini(&infos, &allocator) != RMW_RET_OK) {
    rmw_reset_error();
  }
}

static void cache_node(const rmw_topic_endpoint_info_t * info, const char * name,
  const void * context)
{
  (void)context;
  struct gid_node * entry = cache_slot(info->endpoint_gid);
  snprintf(entry->node, sizeof entry->node, "%s", name);
}

/* This host's id in Fast DDS GUID prefixes (bytes 2-3): a pid in a GID of another host
 * is another host's process. From this process's first publisher, or the relay's word
 * (another process on the shim here had one). */
static uint8_t own_host[2];
static int own_host_known;

void fp_partition_host(unsigned first, unsigned second)
{
  pthread_mutex_lock(&lock);
  own_host[0] = (uint8_t)first;
  own_host[1] = (uint8_t)second;
  own_host_known = 1;
  pthread_mutex_unlock(&lock);
}

void fp_partition_publisher_created(const rmw_publisher_t * publisher)
{
  static atomic_int told;
  rmw_gid_t gid;
  if (atomic_load(&told) || fp_real.rmw_get_gid_for_publisher(publisher, &gid) != RMW_RET_OK) {
    rmw_reset_error();
    return;
  }
  if (gid.data[0] == 0x01 && gid.data[1] == 0x0f && atomic_exchange(&told, 1) == 0) {
    fp_partition_host(gid.data[2], gid.data[3]);
    fp_control_host(gid.data[2], gid.data[3]);
  }
}

int fp_partition_peer(long pid, const char * nodes)
{
  int done = 0;
  pthread_mutex_lock(&lock);
  struct peer * free_slot = NULL;
  for (int i = 0; i < MAX_PEERS && !done; ++i) {
    if (peers[i].pid == pid) {
      free_slot = &peers[i];
      done = 1;
    } else if (peers[i].pid == 0 && free_slot == NULL) {
      free_slot = &peers[i];
    }
  }
  if (free_slot != NULL) {
    if (nodes == NULL) {
      free_slot->pid = 0;
    } else {
      free_slot->pid = pid;
      snprintf(free_slot->nodes, sizeof free_slot->nodes, "%s", nodes);
    }
  }
  pthread_mutex_unlock(&lock);
  return free_slot != NULL || nodes == NULL ? 0 : -1;
}

/* The one node of the peer process whose pid's low 16 bits a Fast DDS GID carries (under
 * the lock): 1, or 0 when no single peer, or a peer of several nodes, matches. */
static int peer_node(const uint8_t * gid, char * out, size_t size)
{
  if (gid[0] != 0x01 || gid[1] != 0x0f || !own_host_known || gid[2] != own_host[0] ||
    gid[3] != own_host[1])
  {
    return 0;  /* not eProsima's, or of another host (or this one's id not known yet) */
  }
  long low = (long)gid[4] | ((long)gid[5] << 8);
  const struct peer * found = NULL;
  for (int i = 0; i < MAX_PEERS; ++i) {
    if (peers[i].pid != 0 && (peers[i].pid & 0xffff) == low) {
      if (found != NULL) {
        return 0;  /* two processes: the GID does not tell them apart */
      }
      found = &peers[i];
    }
  }
  size_t len = found != NULL ? strlen(found->nodes) : 0;
  if (len == 0 || len >= size || strchr(found->nodes, ',') != NULL) {
    return 0;
  }
  memcpy(out, found->nodes, len + 1);
  return 1;
}

/* The node of publisher gid on topic into out (size bytes): 1, or 0 if the graph does not
 * list it (waiting for it until RESOLVE_WAIT_MS after the GID's first take). */
static int publisher_node(const rmw_node_t * node, const char * topic, int query,
  const uint8_t * gid, char * out, size_t size)
{
  for (;;) {
    pthread_mutex_lock(&lock);
    struct gid_node * entry = cached(gid);
    int known = entry != NULL && entry->node[0] != '\0';
    int retry = entry == NULL || monotonic_ms() >= entry->retry_at_ms;
    if (known) {
      snprintf(out, size, "%s", entry->node);
    } else {
      known = peer_node(gid, out, size);
    }
    pthread_mutex_unlock(&lock);
    if (known) {
      return 1;
    }
    if (!retry) {
      return 0;
    }
    each_publisher(node, topic, query, cache_node, NULL);
    pthread_mutex_lock(&lock);
    entry = cached(gid);
    known = entry != NULL && entry->node[0] != '\0';
    if (known) {
      snprintf(out, size, "%s", entry->node);
    } else if ((known = peer_node(gid, out, size)) != 0) {
      /* the relay's word (the graph has not caught up yet) */
    } else if (monotonic_ms() - cache_slot(gid)->first_seen_ms >= RESOLVE_WAIT_MS) {
      /* unknown for RESOLVE_WAIT_MS since its first take: pass, ask again later. Every
       * take of it waits until then, not only the first (a respawned node's messages
       * would cross the cut while the relay's word is on its way). */
      cache_slot(gid)->retry_at_ms = monotonic_ms() + UNKNOWN_RETRY_MS;
      pthread_mutex_unlock(&lock);
      return 0;
    }
    pthread_mutex_unlock(&lock);
    if (known) {
      return 1;
    }
    struct timespec poll = {0, RESOLVE_POLL_MS * 1000000L};
    nanosleep(&poll, NULL);
  }
}

static int cuts(const rmw_node_t * node, const char * node_name, const char * topic,
  int query, const uint8_t * gid);

/* Whether a partition receives at node_name (a take there is to be decided). */
static int receiving_here(const char * node_name)
{
  if (fp_partition_active() == 0) {
    return 0;
  }
  int receiving = 0;
  pthread_mutex_lock(&lock);
  for (int i = 0; i < FP_MAX_PARTITIONS && !receiving; ++i) {
    receiving = table[i].used && receives(&table[i], node_name);
  }
  pthread_mutex_unlock(&lock);
  return receiving;
}

/* Counts a take at node_name seen by every partition receiving there, and cut by the
 * first whose across(p, node_name, context) holds (as drop_if_any: counted once); 1 if
 * cut. */
static int count_cut(const char * node_name,
  int (*across)(const struct partition * p, const char * subscriber, const void * context),
  const void * context)
{
  int cut = 0;
  pthread_mutex_lock(&lock);
  for (int i = 0; i < FP_MAX_PARTITIONS; ++i) {
    struct partition * p = &table[i];
    if (!p->used || !receives(p, node_name)) {
      continue;
    }
    p->seen += 1;
    if (!cut && across(p, node_name, context)) {
      p->cut += 1;
      cut = 1;
    }
  }
  pthread_mutex_unlock(&lock);
  return cut;
}

/* across for a take from one publisher (context: its node, NULL if not resolved). */
static int across_from(const struct partition * p, const char * subscriber,
  const void * context)
{
  return context != NULL && crosses(p, subscriber, context);
}

int fp_partition_cuts(const rmw_node_t * node, const char * node_name, const char * topic,
  const rmw_gid_t * gid)
{
  return cuts(node, node_name, topic, 0, gid->data);
}

int fp_partition_cuts_client(const rmw_node_t * node, const char * node_name,
  const char * reader_topic, const uint8_t * reader_guid)
{
  return cuts(node, node_name, reader_topic, GRAPH_DDS_TOPIC | GRAPH_READERS, reader_guid);
}

static int cuts(const rmw_node_t * node, const char * node_name, const char * topic,
  int query, const uint8_t * gid)
{
  if (!receiving_here(node_name)) {
    return 0;
  }
  char publisher[FP_NAME_SIZE];
  int resolved = publisher_node(node, topic, query, gid, publisher, sizeof publisher);
  if (!resolved && atomic_exchange(&said_unresolved, 1) == 0) {
    fprintf(stderr, "rmw_faultplane: partition: a %s of %.200s is not on this "
      "process's ROS graph: its messages pass until it is\n",
      (query & GRAPH_READERS) ? "client" : "publisher", topic);
  }
  return count_cut(node_name, across_from, resolved ? publisher : NULL);
}

/* ------------------------------------------------------------------ a service's servers */

#define MAX_WRITERS 16

struct writer_nodes {
  size_t count;
  int overflowed;
  char node[MAX_WRITERS][FP_NAME_SIZE];
};

static void collect_node(const rmw_topic_endpoint_info_t * info, const char * name,
  const void * context)
{
  (void)info;
  struct writer_nodes * nodes = (struct writer_nodes *)context;
  if (nodes->count == MAX_WRITERS) {
    nodes->overflowed = 1;
    return;
  }
  snprintf(nodes->node[nodes->count++], FP_NAME_SIZE, "%s", name);
}

/* Whether a call from every node of writers (context) to subscriber crosses p (at least
 * one). */
static int all_cross(const struct partition * p, const char * subscriber, const void * context)
{
  const struct writer_nodes * writers = context;
  for (size_t i = 0; i < writers->count; ++i) {
    if (!crosses(p, subscriber, writers->node[i])) {
      return 0;
    }
  }
  return writers->count > 0 && !writers->overflowed;
}

int fp_partition_cuts_from_all(const rmw_node_t * node, const char * node_name,
  const char * writer_topic)
{
  if (!receiving_here(node_name)) {
    return 0;
  }
  /* Asked at every take while a partition receives here: a server that joins counts. A
   * graph that lists no server's node yet (its node information lags its endpoints) is
   * asked again, for RESOLVE_WAIT_MS at most. */
  struct writer_nodes writers = {0};
  for (int waited = 0; writers.count == 0 && waited <= RESOLVE_WAIT_MS;
    waited += RESOLVE_POLL_MS)
  {
    if (waited > 0) {
      struct timespec poll = {0, RESOLVE_POLL_MS * 1000000L};
      nanosleep(&poll, NULL);
    }
    writers = (struct writer_nodes){0};
    each_publisher(node, writer_topic, GRAPH_DDS_TOPIC, collect_node, &writers);
  }
  return count_cut(node_name, all_cross, &writers);
}

/* ------------------------------------------------------------------ a server's responses */

/* Whether sender's calls go into a side p cuts. */
static int sends_across(const struct partition * p, const char * sender)
{
  return ((p->cuts & CUT_A_TO_B) && member(p->side_a, sender)) ||
         ((p->cuts & CUT_B_TO_A) && member(p->side_b, sender));
}

int fp_partition_cuts_response(const rmw_node_t * node, const char * node_name,
  const char * reader_topic, const uint8_t * reader_guid)
{
  int sending = 0;
  pthread_mutex_lock(&lock);
  for (int i = 0; i < FP_MAX_PARTITIONS && !sending; ++i) {
    sending = table[i].used && sends_across(&table[i], node_name);
  }
  pthread_mutex_unlock(&lock);
  if (!sending) {
    return 0;
  }
  char client[FP_NAME_SIZE];
  if (!publisher_node(node, reader_topic, GRAPH_DDS_TOPIC | GRAPH_READERS, reader_guid, client,
    sizeof client))
  {
    if (atomic_exchange(&said_unresolved, 1) == 0) {
      fprintf(stderr, "rmw_faultplane: partition: a client of %.200s is not on this "
        "process's ROS graph: its responses pass until it is\n", reader_topic);
    }
    return 0;
  }
  /* Counted where it is cut (the client never takes it): seen and cut, by the first
   * partition it crosses. */
  int cut = 0;
  pthread_mutex_lock(&lock);
  for (int i = 0; i < FP_MAX_PARTITIONS && !cut; ++i) {
    struct partition * p = &table[i];
    if (p->used && crosses(p, client, node_name)) {
      p->seen += 1;
      p->cut += 1;
      cut = 1;
    }
  }
  pthread_mutex_unlock(&lock);
  return cut;
}
