/* The shim's control path: a Unix socket to the relay (faultplane_agent.relay).
 *
 * There is no Python and no Zenoh in a native process: the relay, a Python process of
 * the run, is this process's agent on Zenoh. It verifies the coordinator's signed
 * commands and hands them on here in a small line form it has already checked; this side
 * checks them again (the grammar, every length and number) and refuses anything else,
 * installing nothing. Only the run's user can reach the socket (a 0700 directory; the
 * relay checks the peer's uid), so what arrives comes from the relay.
 *
 *   relay -> shim                                shim -> relay
 *   ping | synced                                hello <pid>
 *   peer <pid> <nodes|*|-> (a process on the shim on this host: its nodes, none yet, gone)
 *   host <b2> <b3> (this host's id in Fast DDS GIDs)   host <b2> <b3>
 *   install <req> <id> drop <topic> <rate>       node <+|-> <name>
 *           <seed> <salt> <nodes|*>              pub|sub <+|-> <node> <topic> <type> <index>
 *                                                srv|cli <+|-> <node> <service> <type> <index>
 *   install <req> <id> droprx ... (as drop: at this process's subscriptions)
 *   install <req> <id> delay <topic> <ms>
 *           <jitter_ms> <nodes|*>
 *   install <req> <id> <kind> <topic> <values>   (every kind is a row of kinds.c: burst,
 *           <nodes|*>                              burstrx, duplicate, reorder, limit_rate,
 *                                                  limit_bandwidth, and the three above;
 *                                                  drop_requests and delay_responses,
 *                                                  whose topic is a service's name)
 *   install <req> <id> partition <both|a_to_b|b_to_a> <side_a nodes> <side_b nodes>
 *   install <req> <id> fields <topic> <seed> <nodes|*> <edits> (corrupt_fields, fields.c)
 *   install <req> <id> fieldsrx ... (as fields: at this process's subscriptions)
 *   steps <req> <id> <first> <count> <t:v,...> (a schedule's points, before its install;
 *           a value word may be a number, ramp:<start>:<end>:<over_s> or steps:<count>:
 *           fp_schedule.h)
 *   start <req> <id> <origin_ns> (its schedule counts from then: the entry's barrier)
 *   remove <req> <id>                            ack <req> ok [<id>:<seen>:<dropped>:<delayed>:
 *                                                  <overflowed>:<duplicated>:<reordered>:<mutated> ...]
 *                                                  [+drained:<n>] (delay_responses' drain)
 *   held <req> <service> (its held responses)    ack <req> ok <count>
 *   counters <req> [<id>] | clear <req>          ack <req> err <reason>
 *           (every fault's counters that fit the line, or one fault's; clear: fail-safe)
 *                                                cleared <reason>
 *   tap <req> <*|-|/a,/b> (the published stream   ack <req> ok <sent> <dropped>
 *           on, off: mcap_capture, tap.c)        (the frames go on a channel of their own)
 *
 * Fail-safe: when the relay goes (end of file) or is silent for longer than the lease
 * (its pings stop: it hangs), every fault is removed at once. */
#define _GNU_SOURCE
#include <errno.h>
#include <poll.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include "fp_control.h"
#include "fp_delay.h"
#include "fp_delay_responses.h"
#include "fp_faults.h"
#include "fp_fields.h"
#include "fp_kinds.h"
#include "fp_parse.h"
#include "fp_partition.h"
#include "fp_schedule.h"
#include "fp_received.h"
#include "fp_shim.h"
#include "fp_tap.h"

#define LINE_MAX_BYTES 2048
#define LEASE_MS 1000
#define SYNC_WAIT_MS 2000

static int relay_fd = -1;
static pthread_mutex_t write_lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_mutex_t sync_lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t sync_cond = PTHREAD_COND_INITIALIZER;
static int synced;

static void say(const char * fmt, ...) __attribute__((format(printf, 1, 2)));
static void say(const char * fmt, ...)
{
  va_list args;
  va_start(args, fmt);
  fputs("rmw_faultplane: ", stderr);
  vfprintf(stderr, fmt, args);
  fputc('\n', stderr);
  va_end(args);
}

static void send_line(const char * fmt, ...) __attribute__((format(printf, 1, 2)));
static void send_line(const char * fmt, ...)
{
  char line[LINE_MAX_BYTES];
  va_list args;
  va_start(args, fmt);
  int n = vsnprintf(line, sizeof line - 1, fmt, args);
  va_end(args);
  if (n < 0) {
    return;
  }
  size_t len = (size_t)n < sizeof line - 2 ? (size_t)n : sizeof line - 2;
  line[len++] = '\n';
  pthread_mutex_lock(&write_lock);
  for (size_t done = 0; relay_fd >= 0 && done < len; ) {
    ssize_t w = send(relay_fd, line + done, len - done, MSG_NOSIGNAL);
    if (w < 0 && errno == EINTR) {
      continue;
    }
    if (w <= 0) {
      break;  /* the reader sees the end and runs the fail-safe */
    }
    done += (size_t)w;
  }
  pthread_mutex_unlock(&write_lock);
}

void fp_control_host(unsigned first, unsigned second)
{
  send_line("host %u %u", first, second);
}

void fp_control_node(char sign, const char * name)
{
  send_line("node %c %s", sign, name);
}

void fp_control_endpoint(const char * what, char sign, const char * node, const char * topic,
  const char * type, int index)
{
  send_line("%s %c %s %s %s %d", what, sign, node, topic, type[0] ? type : "?", index);
}

/* ------------------------------------------------------------------ parsing */

static int is_token(const char * s, size_t max)
{
  size_t n = strlen(s);
  if (n == 0 || n > max) {
    return 0;
  }
  for (const char * c = s; *c; ++c) {
    if (!((*c >= 'a' && *c <= 'z') || (*c >= 'A' && *c <= 'Z') || (*c >= '0' && *c <= '9') ||
      *c == '_' || *c == '-'))
    {
      return 0;
    }
  }
  return 1;
}

static int is_ros_name(const char * s)
{
  size_t n = strlen(s);
  if (n < 1 || n >= FP_NAME_SIZE || s[0] != '/') {
    return 0;
  }
  for (const char * c = s; *c; ++c) {
    if (!((*c >= 'a' && *c <= 'z') || (*c >= 'A' && *c <= 'Z') || (*c >= '0' && *c <= '9') ||
      *c == '_' || *c == '/' || *c == '~'))
    {
      return 0;
    }
  }
  return 1;
}

static int is_node_list(const char * s)
{
  if (strcmp(s, "*") == 0) {
    return 1;
  }
  if (strlen(s) + 3 > FP_NODES_SIZE) {
    return 0;
  }
  char copy[FP_NODES_SIZE];
  snprintf(copy, sizeof copy, "%s", s);
  char * save = NULL;
  int count = 0;
  for (char * name = strtok_r(copy, ",", &save); name; name = strtok_r(NULL, ",", &save)) {
    if (!is_ros_name(name)) {
      return 0;
    }
    ++count;
  }
  return count > 0 && s[strlen(s) - 1] != ',' && strstr(s, ",,") == NULL;
}

#define MAX_WORDS 12

/* Splits line at single spaces into at most MAX_WORDS words; -1 if there are more. */
static int split(char * line, char ** words)
{
  int n = 0;
  char * save = NULL;
  for (char * w = strtok_r(line, " ", &save); w; w = strtok_r(NULL, " ", &save)) {
    if (n == MAX_WORDS) {
      return -1;
    }
    words[n++] = w;
  }
  return n;
}

static void fail_safe(const char * why)
{
  int removed = fp_clear_faults() + fp_partition_clear();
  fp_schedule_forget_all();
  fp_delay_release_all();
  fp_tap_off();  /* as a Python agent clears its taps */
  fp_rx_release_all();
  if (removed > 0) {
    say("%s: removed %d fault(s) (fail-safe)", why, removed);
  }
}

/* The checks every install line shares, then the kind's own (its values). */
static const char * install_listed(const struct fp_control_kind * kind, char ** w, int n)
{
  if (n != 6 + kind->values) {
    return kind->usage;
  }
  if (!is_token(w[2], FP_ID_SIZE - 1)) {
    return "bad fault id";
  }
  if (!is_ros_name(w[4])) {
    return "bad topic name";
  }
  if (!is_node_list(w[n - 1])) {
    return "bad node list";
  }
  return kind->install(w[2], w[4], w + 5, w[n - 1], kind->variant);
}

/* install <req> <id> fields|fieldsrx <topic> <seed> <nodes> <edits> (corrupt_fields at the
 * publishers or the subscriptions; fields.c parses the edits); checked against the type
 * of this process's endpoints on topic. */
static const char * install_fields(char ** w, int n)
{
  static char why[320];
  struct fp_field_edits edits;
  long long seed = 0;
  if (n != 8) {
    return "install fields takes 7 arguments";
  }
  if (!is_token(w[2], FP_ID_SIZE - 1)) {
    return "bad fault id";
  }
  if (!is_ros_name(w[4])) {
    return "bad topic name";
  }
  if (!fp_parse_integer(w[5], &seed)) {
    return "seed must be an integer";
  }
  if (!is_node_list(w[6])) {
    return "bad node list";
  }
  if (fp_fields_parse(w[7], &edits) != 0) {
    return "bad field edits";
  }
  char reason[256];
  if (fp_publishers_check_fields(w[4], &edits, reason, sizeof reason) != 0) {
    snprintf(why, sizeof why, "%s", reason);
    return why;
  }
  int received = strcmp(w[3], "fieldsrx") == 0;
  return fp_install_fields(w[2], w[4], seed, w[6], &edits, received) == 0 ? NULL :
    "fault table full";
}

/* install <req> <id> partition <direction> <side_a> <side_b> */
static const char * install_partition(char ** w, int n)
{
  if (n != 7) {
    return "install partition takes 6 arguments";
  }
  if (!is_token(w[2], FP_ID_SIZE - 1)) {
    return "bad fault id";
  }
  if (strcmp(w[4], "both") != 0 && strcmp(w[4], "a_to_b") != 0 && strcmp(w[4], "b_to_a") != 0) {
    return "direction must be both, a_to_b or b_to_a";
  }
  if (strcmp(w[5], "*") == 0 || strcmp(w[6], "*") == 0 || !is_node_list(w[5]) ||
    !is_node_list(w[6]))
  {
    return "bad node list";
  }
  return fp_partition_install(w[2], w[4], w[5], w[6]) == 0 ? NULL : "partition table full";
}

/* install <req> <id> <kind> <topic> <values...> <nodes>: a kind of fp_kinds.h's table, or a
 * partition (its sides instead of a topic), or field edits (their own form) */
static const char * install(char ** w, int n)
{
  if (n > 3 && strcmp(w[3], "partition") == 0) {
    return install_partition(w, n);
  }
  if (n > 3 && (strcmp(w[3], "fields") == 0 || strcmp(w[3], "fieldsrx") == 0)) {
    return install_fields(w, n);
  }
  const struct fp_control_kind * kind = n > 3 ? fp_find_control_kind(w[3]) : NULL;
  if (kind == NULL) {
    return n > 3 ? "rmw_faultplane has no fault kind" :
           "install takes <id> <kind> <topic> <values> <nodes>";
  }
  return install_listed(kind, w, n);
}

/* The ack of request req: ok, or err and the refusal. */
static void answer(const char * req, const char * refused)
{
  if (refused == NULL) {
    send_line("ack %s ok", req);
  } else {
    send_line("ack %s err %s", req, refused);
  }
}

static void handle_line(char * line)
{
  char * w[MAX_WORDS];
  int n = split(line, w);
  if (n <= 0) {
    return;  /* an empty line, or more words than any command has: no request id to name */
  }
  if (strcmp(w[0], "ping") == 0 && n == 1) {
    return;
  }
  if (strcmp(w[0], "synced") == 0 && n == 1) {
    pthread_mutex_lock(&sync_lock);
    synced = 1;
    pthread_cond_broadcast(&sync_cond);
    pthread_mutex_unlock(&sync_lock);
    return;
  }
  if (strcmp(w[0], "host") == 0) {
    long long first = -1, second = -1;
    if (n == 3 && fp_parse_integer(w[1], &first) && fp_parse_integer(w[2], &second) &&
      first >= 0 && first <= 255 && second >= 0 && second <= 255)
    {
      fp_partition_host((unsigned)first, (unsigned)second);
    } else {
      say("refused a host line");
    }
    return;
  }
  if (strcmp(w[0], "peer") == 0) {
    long long pid = 0;
    int gone = n == 3 && strcmp(w[2], "-") == 0;
    int none = n == 3 && strcmp(w[2], "*") == 0;
    if (n != 3 || !fp_parse_integer(w[1], &pid) || pid <= 0 || pid > 0x7fffffff ||
      !(gone || none || is_node_list(w[2])) ||
      fp_partition_peer((long)pid, gone ? NULL : none ? "" : w[2]) != 0)
    {
      say("refused a peer line");
    }
    return;
  }
  if (n < 2 || !is_token(w[1], 32)) {
    say("refused a control line without a request id");
    return;
  }
  if (strcmp(w[0], "install") == 0) {
    const char * refused = install(w, n);
    if (n > 2) {
      fp_schedule_forget(w[2]);  /* whatever the install did, its assembly is done */
    }
    answer(w[1], refused);
  } else if (strcmp(w[0], "remove") == 0 && n == 3 && is_token(w[2], FP_ID_SIZE - 1)) {
    char counters[256];
    (void)fp_delay_responses_take_drained();  /* a fail-safe's, left over */
    if (!fp_remove_fault(w[2], counters, sizeof counters)) {
      fp_partition_remove(w[2], counters, sizeof counters);
    }
    int drained = fp_delay_responses_take_drained();
    if (drained > 0) {  /* "+": no fault id starts so */
      send_line("ack %s ok %s +drained:%d", w[1], counters, drained);
    } else {
      send_line("ack %s ok %s", w[1], counters);
    }
  } else if (strcmp(w[0], "steps") == 0) {
    const char * refused = n > 2 && is_token(w[2], FP_ID_SIZE - 1) ?
      fp_schedule_chunk(w + 2, n - 2) : "bad fault id";
    answer(w[1], refused);
  } else if (strcmp(w[0], "start") == 0 && n == 4 && is_token(w[2], FP_ID_SIZE - 1)) {
    long long origin_ns = 0;
    if (!fp_parse_integer(w[3], &origin_ns) || origin_ns <= 0) {
      send_line("ack %s err start takes <id> <origin_ns>, a positive integer", w[1]);
    } else {
      fp_start_schedule(w[2], origin_ns);
      send_line("ack %s ok", w[1]);
    }
  } else if (strcmp(w[0], "counters") == 0 && n == 2) {
    char counters[LINE_MAX_BYTES - 64];
    fp_describe_counters(counters, sizeof counters);
    fp_partition_describe(counters, sizeof counters);
    send_line("ack %s ok %s", w[1], counters);
  } else if (strcmp(w[0], "counters") == 0 && n == 3) {
    /* one fault's: the relay asks for those a full line left out */
    char counters[256];
    if (!fp_fault_counters(w[2], counters, sizeof counters)) {
      fp_partition_counters(w[2], counters, sizeof counters);
    }
    send_line("ack %s ok %s", w[1], counters);
  } else if (strcmp(w[0], "held") == 0 && n == 3) {
    /* held <req> <service>: the responses its line still holds (a delay_responses'
     * removal drains them; the relay waits for 0) */
    if (is_ros_name(w[2])) {
      send_line("ack %s ok %d", w[1], fp_delay_responses_held(w[2]));
    } else {
      send_line("ack %s err bad service name", w[1]);
    }
  } else if (strcmp(w[0], "tap") == 0 && n == 3) {
    /* tap <req> <*|-|topics>: the published stream on (every topic, these) or off (tap.c) */
    unsigned long long sent = 0, dropped = 0;
    const char * refused = strcmp(w[2], "-") == 0 || strcmp(w[2], "*") == 0 ||
      (is_node_list(w[2]) && strchr(w[2], '~') == NULL) ? NULL : "bad topic list";
    if (refused == NULL) {
      refused = fp_tap_set(w[2], &sent, &dropped);
    }
    if (refused == NULL) {
      send_line("ack %s ok %llu %llu", w[1], sent, dropped);
    } else {
      send_line("ack %s err %s", w[1], refused);
    }
  } else if (strcmp(w[0], "clear") == 0 && n == 2) {
    fail_safe("the coordinator is gone");  /* the relay's fail-safe: its token went */
    send_line("ack %s ok", w[1]);
  } else {
    send_line("ack %s err unknown command %.40s (%d words)", w[1], w[0], n);
  }
}

/* ------------------------------------------------------------------ the reader */

static void * reader(void * arg)
{
  (void)arg;
  char buffer[LINE_MAX_BYTES];
  size_t used = 0;
  int discarding = 0;  /* inside a line that was too long: skip to its end */
  int lease_expired = 0;
  for (;;) {
    struct pollfd pfd = {relay_fd, POLLIN, 0};
    int ready = poll(&pfd, 1, LEASE_MS);
    if (ready < 0 && errno == EINTR) {
      continue;
    }
    if (ready == 0) {
      if (!lease_expired) {
        lease_expired = 1;
        fail_safe("the relay is silent past its lease");
        send_line("cleared lease");
      }
      continue;
    }
    ssize_t got = ready > 0 ? recv(relay_fd, buffer + used, sizeof buffer - used, 0) : -1;
    if (got < 0 && errno == EINTR) {
      continue;
    }
    if (got <= 0) {
      fail_safe("the relay is gone");
      break;
    }
    lease_expired = 0;
    used += (size_t)got;
    char * start = buffer;
    char * newline;
    while ((newline = memchr(start, '\n', used - (size_t)(start - buffer))) != NULL) {
      *newline = '\0';
      if (discarding) {
        discarding = 0;
      } else {
        handle_line(start);
      }
      start = newline + 1;
    }
    used -= (size_t)(start - buffer);
    memmove(buffer, start, used);
    if (used == sizeof buffer) {
      if (!discarding) {
        say("refused a control line longer than %d bytes", LINE_MAX_BYTES);
      }
      discarding = 1;
      used = 0;
    }
  }
  pthread_mutex_lock(&write_lock);
  close(relay_fd);
  relay_fd = -1;
  pthread_mutex_unlock(&write_lock);
  pthread_mutex_lock(&sync_lock);
  synced = 1;  /* nobody is going to sync us: run unfaulted */
  pthread_cond_broadcast(&sync_cond);
  pthread_mutex_unlock(&sync_lock);
  return NULL;
}

static void start(void)
{
  const char * path = getenv(FP_ENV_SOCKET);
  if (path == NULL || path[0] == '\0') {
    return;  /* not handed a run: forward only */
  }
  struct sockaddr_un address;
  memset(&address, 0, sizeof address);
  address.sun_family = AF_UNIX;
  if (strlen(path) >= sizeof address.sun_path) {
    say("%s is too long for a Unix socket path: running unfaulted", FP_ENV_SOCKET);
    return;
  }
  memcpy(address.sun_path, path, strlen(path) + 1);
  int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0 || connect(fd, (struct sockaddr *)&address, sizeof address) != 0) {
    say("no relay at %s (%s): running unfaulted", path, strerror(errno));
    if (fd >= 0) {
      close(fd);
    }
    return;
  }
  relay_fd = fd;
  send_line("hello %d", (int)getpid());
  pthread_t thread;
  if (pthread_create(&thread, NULL, reader, NULL) != 0) {
    say("cannot start the control thread: running unfaulted");
    close(fd);
    relay_fd = -1;
    return;
  }
  pthread_detach(thread);
  /* As the Python agent's startup gate: the process's first messages wait (a bounded
   * time) until the active faults are installed. */
  struct timespec deadline;
  fp_deadline_after_ms(SYNC_WAIT_MS, &deadline);
  pthread_mutex_lock(&sync_lock);
  while (!synced) {
    if (pthread_cond_timedwait(&sync_cond, &sync_lock, &deadline) == ETIMEDOUT) {
      say("the relay did not sync within %d ms: starting anyway", SYNC_WAIT_MS);
      break;
    }
  }
  pthread_mutex_unlock(&sync_lock);
}

void fp_deadline_after_ms(long ms, struct timespec * out)
{
  clock_gettime(CLOCK_REALTIME, out);
  out->tv_sec += ms / 1000;
  out->tv_nsec += (ms % 1000) * 1000000L;
  if (out->tv_nsec >= 1000000000L) {
    out->tv_sec += 1;
    out->tv_nsec -= 1000000000L;
  }
}

void fp_control_start(void)
{
  static pthread_once_t once = PTHREAD_ONCE_INIT;
  pthread_once(&once, start);
}
