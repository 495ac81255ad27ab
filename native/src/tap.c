/* The publish tap: while a capture records the published stream, every message a
 * publisher of a tapped topic publishes, before any fault, is serialized in the
 * publishing thread (the node may reuse its message right after) and queued; one sender
 * thread writes it to the relay on a connection of its own, the tap channel, so control
 * lines never wait behind a large message:
 *
 *   tap <pid>                                                   (once, the channel's hello)
 *   <topic> <type> <identity> <seq> <time_ns> <length>\n <length> bytes of CDR  (per message)
 *
 * The relay signs each as a Python agent's tap frame (faultplane_agent.relay). Publish
 * never waits: past FP_TAP_QUEUE_MESSAGES or FP_TAP_QUEUE_BYTES queued a message is not
 * tapped and is counted dropped, which the relay reports when the tap goes off. */
#define _GNU_SOURCE
#include <errno.h>
#include <poll.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include "fp_control.h"
#include "fp_faults.h"
#include "fp_publish_work.h"
#include "fp_serialized.h"
#include "fp_tap.h"

#define HEADER_BYTES (3 * FP_NAME_SIZE + 128)

struct frame {
  char header[HEADER_BYTES];
  size_t header_length;
  rmw_serialized_message_t message;
  struct frame * next;
};

atomic_int fp_tap_on;  /* fp_tapping(); changed by set_tap_on only */
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t queued_cond = PTHREAD_COND_INITIALIZER;  /* a frame for the sender */
static pthread_cond_t idle_cond = PTHREAD_COND_INITIALIZER;    /* the queue emptied */
static char wanted[FP_NODES_SIZE];  /* "*" or "/a,/b" */
static struct frame * head;
static struct frame * tail;
static size_t queued_messages;
static size_t queued_bytes;
static int writing;  /* the sender is writing a frame it took */
static int channel_fd = -1;
static int sender_started;
static unsigned long long sent_frames;
static unsigned long long dropped_messages;

static int wanted_topic(const char * topic)
{
  if (strcmp(wanted, "*") == 0) {
    return 1;
  }
  size_t length = strlen(topic);
  for (const char * at = wanted; *at != '\0'; ) {
    const char * end = strchr(at, ',');
    size_t part = end != NULL ? (size_t)(end - at) : strlen(at);
    if (part == length && memcmp(at, topic, length) == 0) {
      return 1;
    }
    if (end == NULL) {
      break;
    }
    at = end + 1;
  }
  return 0;
}

static int write_all(int fd, const void * data, size_t length)
{
  const char * bytes = data;
  for (size_t done = 0; done < length; ) {
    ssize_t w = send(fd, bytes + done, length - done, MSG_NOSIGNAL);
    if (w < 0 && errno == EINTR) {
      continue;
    }
    if (w <= 0) {
      return 0;
    }
    done += (size_t)w;
  }
  return 1;
}

static void discard_frame(struct frame * frame)
{
  fp_serialized_discard(&frame->message);
  free(frame);
}

static void * sender(void * arg)
{
  (void)arg;
  for (;;) {
    pthread_mutex_lock(&lock);
    while (head == NULL) {
      pthread_cond_wait(&queued_cond, &lock);
    }
    struct frame * frame = head;
    head = frame->next;
    if (head == NULL) {
      tail = NULL;
    }
    --queued_messages;
    queued_bytes -= frame->message.buffer_length;
    writing = 1;
    int fd = channel_fd;
    pthread_mutex_unlock(&lock);
    int ok = fd >= 0 && write_all(fd, frame->header, frame->header_length) &&
      write_all(fd, frame->message.buffer, frame->message.buffer_length);
    discard_frame(frame);
    pthread_mutex_lock(&lock);
    writing = 0;
    if (ok) {
      ++sent_frames;
    } else {
      ++dropped_messages;
      if (fd >= 0 && fd == channel_fd) {  /* the relay is gone: the control path says so */
        close(channel_fd);
        channel_fd = -1;
      }
    }
    if (head == NULL) {
      pthread_cond_broadcast(&idle_cond);
    }
    pthread_mutex_unlock(&lock);
  }
  return NULL;
}

/* 1 if the relay closed the channel (it never writes on it: readable is its end). */
static int channel_closed(int fd)
{
  struct pollfd pfd = {fd, POLLIN | POLLRDHUP, 0};
  return poll(&pfd, 1, 0) > 0;
}

/* With the lock held: the tap channel to the relay's socket, and its hello. */
static const char * open_channel(void)
{
  static char why[256];
  const char * path = getenv(FP_ENV_SOCKET);
  struct sockaddr_un address;
  memset(&address, 0, sizeof address);
  address.sun_family = AF_UNIX;
  if (path == NULL || strlen(path) >= sizeof address.sun_path) {
    return "no relay socket to open the tap channel on";
  }
  memcpy(address.sun_path, path, strlen(path) + 1);
  int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  char hello[32];
  int length = snprintf(hello, sizeof hello, "tap %d\n", (int)getpid());
  if (fd < 0 || connect(fd, (struct sockaddr *)&address, sizeof address) != 0 ||
    !write_all(fd, hello, (size_t)length))
  {
    snprintf(why, sizeof why, "cannot open the tap channel to the relay: %s", strerror(errno));
    if (fd >= 0) {
      close(fd);
    }
    return why;
  }
  channel_fd = fd;
  return NULL;
}

/* The tap on or off, counted once in the publish path's idle word (fp_publish_work.h). */
static void set_tap_on(int on)
{
  if (atomic_exchange(&fp_tap_on, on) != on) {
    fp_publish_work_add(on ? 1 : -1);
  }
}

static void after_fork_in_child(void)
{
  /* The sender thread did not survive the fork, nor did anyone holding the lock: a
   * forked child taps nothing (an exec'd one starts afresh). */
  pthread_mutex_init(&lock, NULL);
  set_tap_on(0);
  head = tail = NULL;
  queued_messages = queued_bytes = 0;
  writing = 0;
  sender_started = 0;
  if (channel_fd >= 0) {
    close(channel_fd);
    channel_fd = -1;
  }
}

static void register_fork_handler(void)
{
  pthread_atfork(NULL, NULL, after_fork_in_child);
}

static void drain(void)
{
  struct timespec deadline;
  fp_deadline_after_ms(FP_TAP_DRAIN_MS, &deadline);
  while ((head != NULL || writing) && sender_started) {
    if (pthread_cond_timedwait(&idle_cond, &lock, &deadline) == ETIMEDOUT) {
      break;
    }
  }
}

void fp_tap_off(void)
{
  pthread_mutex_lock(&lock);
  set_tap_on(0);
  wanted[0] = '\0';
  pthread_mutex_unlock(&lock);
}

const char * fp_tap_set(const char * topics, unsigned long long * sent,
  unsigned long long * dropped)
{
  static pthread_once_t fork_once = PTHREAD_ONCE_INIT;
  pthread_once(&fork_once, register_fork_handler);
  const char * refused = NULL;
  pthread_mutex_lock(&lock);
  if (strcmp(topics, "-") == 0) {
    set_tap_on(0);
    wanted[0] = '\0';
    drain();  /* what was published before the tap went off goes out before the ack */
  } else {
    if (channel_fd >= 0 && channel_closed(channel_fd) && !writing) {
      close(channel_fd);  /* a relay that closed it (it refused a frame): a new one */
      channel_fd = -1;
    }
    if (channel_fd < 0) {
      refused = open_channel();
    }
    if (refused == NULL && !sender_started) {
      pthread_t thread;
      if (pthread_create(&thread, NULL, sender, NULL) != 0) {
        refused = "cannot start the tap's sender thread";
      } else {
        pthread_detach(thread);
        sender_started = 1;
      }
    }
    if (refused == NULL) {
      snprintf(wanted, sizeof wanted, "%s", topics);
      set_tap_on(1);
    }
  }
  *sent = sent_frames;
  *dropped = dropped_messages;
  pthread_mutex_unlock(&lock);
  return refused;
}

void fp_tap_publish(const char * topic, const char * type, const char * identity, uint64_t seq,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  struct timespec now;
  clock_gettime(CLOCK_REALTIME, &now);
  pthread_mutex_lock(&lock);
  int wants = atomic_load(&fp_tap_on) && wanted_topic(topic);
  if (wants && queued_messages >= FP_TAP_QUEUE_MESSAGES) {
    ++dropped_messages;  /* full: not even serialized */
    wants = 0;
  }
  pthread_mutex_unlock(&lock);
  if (!wants) {
    return;
  }
  struct frame * frame = malloc(sizeof *frame);
  if (frame != NULL &&
    fp_serialized_copy(&frame->message, type_support, ros_message, serialized) != RMW_RET_OK)
  {
    free(frame);
    frame = NULL;
  }
  if (frame != NULL) {
    int length = snprintf(frame->header, sizeof frame->header, "%s %s %s %llu %lld %zu\n",
        topic, type[0] != '\0' ? type : "?", identity, (unsigned long long)seq,
        (long long)now.tv_sec * 1000000000LL + now.tv_nsec, frame->message.buffer_length);
    frame->header_length = length > 0 && (size_t)length < sizeof frame->header ?
      (size_t)length : 0;
    frame->next = NULL;
  }
  pthread_mutex_lock(&lock);
  if (frame == NULL || frame->header_length == 0 ||
    queued_messages >= FP_TAP_QUEUE_MESSAGES ||
    queued_bytes + frame->message.buffer_length > FP_TAP_QUEUE_BYTES)
  {
    ++dropped_messages;
    pthread_mutex_unlock(&lock);
    if (frame != NULL) {
      discard_frame(frame);
    }
    return;
  }
  if (tail != NULL) {
    tail->next = frame;
  } else {
    head = frame;
  }
  tail = frame;
  ++queued_messages;
  queued_bytes += frame->message.buffer_length;
  pthread_cond_signal(&queued_cond);
  pthread_mutex_unlock(&lock);
}
