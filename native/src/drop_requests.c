/* drop_requests at a native server (or, placed at the clients, at a native client before
 * it sends: the request never leaves, its call never completes): the Python stage's decision
 * (SeededChoice.chooses_key), keyed on the same call key (fp_request_key.h: the digest of
 * the request's repr) and the request's sequence number, so a seed drops the same
 * requests whether the server is rclpy or C. */
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>

#include "fp_faults.h"
#include "fp_kinds.h"
#include "fp_request_key.h"
#include "fp_seeded.h"
#include "fp_services.h"

/* fp_install_seeded's check: a refusal if a server or client of service here has a
 * request type the shim cannot key. */
static const char * check_keyable(const char * service)
{
  static char refusal[400];  /* only the control thread installs */
  char why[256];
  if (fp_services_check_keyable(service, why, sizeof why) == 0) {
    return NULL;
  }
  snprintf(refusal, sizeof refusal, "drop_requests on %.60s: %.300s", service, why);
  return refusal;
}

/* values: <rate> <seed> <salt>; refused if a server or client of the service here has a
 * request type the shim cannot key. */
const char * fp_drop_requests_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant)
{
  struct fp_fault f = {.kind = variant == FP_DROP_REQUESTS_SENT ? FP_KIND_DROP_REQUESTS_SENT :
    FP_KIND_DROP_REQUESTS};
  return fp_install_seeded(&f, id, topic, nodes,
           (struct fp_seeded_words){values[0], values[1], values[2]}, FP_KIND_NONE, "",
           check_keyable);
}

struct keyed_call {
  const struct fp_call * call;
  int keyed;  /* 0: not yet, 1: key holds it, -1: the request cannot be keyed */
  char key[FP_REQUEST_KEY_SIZE];
};

static int chooses(struct fp_fault * fault, int slot, void * context)
{
  (void)slot;
  struct keyed_call * c = context;
  if (c->keyed == 0) {  /* once per call, and only when a fault applies */
    c->keyed = fp_request_key(c->call->request_type, c->call->request, c->key) == 0 ? 1 : -1;
    static atomic_int said;
    if (c->keyed < 0 && atomic_exchange(&said, 1) == 0) {
      /* an endpoint created after the install, of a type the install would refuse */
      fprintf(stderr, "rmw_faultplane: drop_requests on %.200s: a request of a type the "
        "shim cannot key (arrays, sequences, wstrings): such requests pass\n", fault->topic);
    }
  }
  fault->seen += 1;
  int ok = 0;
  uint64_t base = c->keyed > 0 ?
    fp_identity_base(fault->seed, fault->topic, fault->salt, "", c->key, &ok) : 0;
  /* As drop_if_any: the first fault that chooses the request drops (and counts) it. */
  if (ok && fp_chooses(base, (uint64_t)c->call->seq, fault->threshold, fault->all)) {
    fault->dropped += 1;
    return 1;
  }
  return 0;
}

int fp_drop_requests_chooses(const struct fp_call * call)
{
  struct keyed_call context = {.call = call};
  return fp_each_fault(call->sent ? FP_KIND_DROP_REQUESTS_SENT : FP_KIND_DROP_REQUESTS,
    call->service, call->node, chooses, &context);
}
