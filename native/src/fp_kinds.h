/* The fault kinds a control line installs by table (kinds.c): the native half of the
 * recipe "a fault kind is looked up". A kind's file (drop.c, delay.c, duplicate.c, reorder.c, limit_rate.c,
 * limit_bandwidth.c; the service kinds: drop_requests.c, delay.c's delay_responses)
 * holds its install function (drop's, with bursts too: drop.c), its stage and its row in the table; control.c checks
 * what every install line shares (id, topic, nodes, the word count) and hands the
 * kind's own values on:
 *
 *   install <req> <id> <kind> <topic> <value> ... <nodes|*>
 */
#ifndef FP_KINDS_H_
#define FP_KINDS_H_

struct fp_control_kind {
  const char * name;   /* the line's kind word */
  int values;          /* the words between the topic and the node list */
  const char * usage;  /* the refusal of a line with another number of words */
  /* Installs fault id: NULL, or why not (a value out of its bounds, the table full).
   * variant: the row's, for a function that installs several words (drop's). */
  const char * (*install)(const char * id, const char * topic, char ** values,
    const char * nodes, int variant);
  int variant;
};

/* drop's variants (drop.c): at the subscribers, with bursts. */
#define FP_DROP_RECEIVED 1
#define FP_DROP_BURSTY 2
/* drop_requests' variant (drop_requests.c): at this process's clients, before they send. */
#define FP_DROP_REQUESTS_SENT 1
/* delay's variant (delay.c): delay_responses, the responses of a service's servers here. */
#define FP_DELAY_RESPONSES 2  /* delay's variant 1 is FP_AT_SUBSCRIBERS */
/* The other kinds' variant at the subscriptions (subscriber_chain.c): "<kind>rx". */
#define FP_AT_SUBSCRIBERS 1

/* The kind a control line names, or NULL. */
const struct fp_control_kind * fp_find_control_kind(const char * name);

/* The kinds' install functions (each in its kind's file). */
const char * fp_drop_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant);
const char * fp_delay_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant);
const char * fp_duplicate_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant);
const char * fp_reorder_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant);
const char * fp_limit_rate_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant);
const char * fp_limit_bandwidth_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant);
const char * fp_drop_requests_install(const char * id, const char * topic, char ** values,
  const char * nodes, int variant);

#endif  /* FP_KINDS_H_ */
