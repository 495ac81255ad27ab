/* delay_responses' exit (delay_responses.c; its hold: fp_services.h). */
#ifndef FP_DELAY_RESPONSES_H_
#define FP_DELAY_RESPONSES_H_

#include "fp_faults.h"

/* A fault is gone: if it was the service's last delay_responses, what the service's line
 * holds is sent on a pace that ends within its max_drain_ms. */
void fp_delay_responses_removed(const struct fp_fault * fault);

/* How many responses the last removal drained, once (then 0): the control thread's. */
int fp_delay_responses_take_drained(void);

/* How many responses of service the line still holds (the relay's drain wait). */
int fp_delay_responses_held(const char * service);

#endif  /* FP_DELAY_RESPONSES_H_ */
