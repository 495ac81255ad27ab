/* delay_responses at a native server: the response is copied (the server may reuse its
 * own) and sent from the delay scheduler thread after ms ± jitter_ms / 2 (the faults that
 * apply add), in FIFO order per service, at most FP_MAX_IN_FLIGHT held (past that:
 * dropped, counted overflowed by the first fault, as the Python ServiceChain counts); the
 * counters are hold_on_line's: seen, then delayed. When the last delay_responses on the
 * service goes, what its line holds is sent on a pace that ends within the fault's
 * max_drain_ms (the Python DelayLine.close); the relay waits for the line to empty
 * (held <req> <service>) before the removal's ack, as the Python agent's removal waits
 * for the drain. With another left, the held ones keep their times. A held response is
 * checked against the partitions when it is sent, as a fresh one is. Its install is
 * delay's (delay.c, the FP_DELAY_RESPONSES variant). */
#include <stdio.h>
#include <stdlib.h>

#include "fp_delay.h"
#include "fp_delay_responses.h"
#include "fp_faults.h"
#include "fp_fields.h"
#include "fp_forward.h"
#include "fp_services.h"

struct held_response {
  const rmw_service_t * service;
  rmw_request_id_t header;
  const rosidl_message_type_support_t * type;
  void * response;
};

struct totals {
  double ms, jitter_ms;
  int faults;
};

static int add_hold(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  struct totals * t = context;
  t->ms += fault->ms;
  t->jitter_ms += fault->jitter_ms;
  t->faults += 1;
  fault->seen += 1;
  return 0;
}

static int count_delayed(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  (void)context;
  fault->delayed += 1;
  return 0;
}

static int count_overflowed(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  (void)context;
  fault->overflowed += 1;
  return 1;  /* the first only */
}

static void forget(void * context)
{
  struct held_response * held = context;
  fp_fields_release(held->type, held->response);
  free(held);
}

static void send_held(void * context)
{
  struct held_response * held = context;
  /* A partition opened while it was held cuts it now (services.c). */
  (void)fp_service_send_response(held->service, &held->header, held->response);
  forget(held);
}

/* service's line on the delay scheduler: "srv:<service>" (no topic starts so). */
static void line_of(const char * service, char * line, size_t size)
{
  snprintf(line, size, "srv:%s", service);
}

/* What the last removal drained (the control thread's: every removal runs there). */
static int last_drained;

void fp_delay_responses_removed(const struct fp_fault * fault)
{
  if (fault->kind != FP_KIND_DELAY_RESPONSES ||
    fp_kind_open(FP_KIND_DELAY_RESPONSES, fault->topic))
  {
    return;
  }
  char line[FP_NAME_SIZE + 8];
  line_of(fault->topic, line, sizeof line);
  last_drained = fp_delay_drain_line(line, fault->max_drain_ms);
}

int fp_delay_responses_take_drained(void)
{
  int drained = last_drained;
  last_drained = 0;
  return drained;
}

int fp_delay_responses_held(const char * service)
{
  char line[FP_NAME_SIZE + 8];
  line_of(service, line, sizeof line);
  return fp_delay_line_holds(line);
}

int fp_delay_responses_hold(const rmw_service_t * service, const char * node,
  const rosidl_message_type_support_t * response_type, const rmw_request_id_t * header,
  const void * response)
{
  const char * name = service->service_name;
  struct totals totals = {0};
  fp_each_fault(FP_KIND_DELAY_RESPONSES, name, node, add_hold, &totals);
  if (totals.faults == 0) {
    return 0;
  }
  struct held_response * held = calloc(1, sizeof *held);
  void * copy = held != NULL ? fp_message_copy(response_type, response) : NULL;
  if (copy == NULL) {
    free(held);
    return 0;  /* no memory, or not copyable: sent now, unfaulted rather than lost */
  }
  *held = (struct held_response){.service = service, .header = *header, .type = response_type,
    .response = copy};
  char line[FP_NAME_SIZE + 8];
  line_of(name, line, sizeof line);
  if (fp_delay_call_after(service, line, totals.ms, totals.jitter_ms, send_held, forget,
    held) == FP_DELAY_HELD)
  {
    fp_each_fault(FP_KIND_DELAY_RESPONSES, name, node, count_delayed, NULL);
  } else {
    forget(held);
    fp_each_fault(FP_KIND_DELAY_RESPONSES, name, node, count_overflowed, NULL);
  }
  return 1;
}
