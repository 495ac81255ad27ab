/* Schedules in native processes (faultplane.ramp / faultplane.steps), as
 * faultplane_agent.schedules: a fault's one scheduled value (drop's, duplicate's and
 * reorder's rate, delay's ms, limit_rate's hz, limit_bandwidth's bytes_per_s) follows
 * the schedule from its origin, the wall time the coordinator's entry barrier returned
 * (the relay's "start" line; t = 0 until it comes), the instant every Python agent counts
 * from, so both sides are in force with the same value at the same instant.
 *
 * On the control line a value word is a number, "ramp:<start>:<end>:<over_s>", or
 * "steps:<count>": the points of the fault's steps, sent before its install line in
 * chunks (a control line holds about 40 of the 1000 a schedule may have):
 *
 *   steps <req> <id> <first> <count> <t:v,t:v,...>
 *
 * <first>: the index of the chunk's first point (the chunks of one fault come in order,
 * from 0; a chunk out of order, past count or with a point that does not parse drops the
 * fault's assembly), <count>: the schedule's number of points. The install line takes
 * the assembled points only when all count came; whatever it refuses, nothing is
 * installed and the assembly is gone. */
#ifndef FP_SCHEDULE_H_
#define FP_SCHEDULE_H_

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FP_MAX_STEPS 1000  /* schedules.MAX_STEPS */

struct fp_schedule {
  int ramp;        /* 1: start, end, over_s; 0: steps */
  double start;
  double end;
  double over_s;
  int count;       /* steps: the points, times increasing */
  double times[FP_MAX_STEPS];
  double values[FP_MAX_STEPS];
};

/* The value in force t_s seconds after the origin (Ramp.at / Steps.at, bit for bit). */
__attribute__((visibility("default"))) double fp_schedule_at(const struct fp_schedule * schedule,
  double t_s);

/* The lowest value the schedule takes (delay's check of its jitter). */
double fp_schedule_lowest(const struct fp_schedule * schedule);

/* Drops fault id's assembly, if any (control.c, after each install line). */
void fp_schedule_forget(const char * id);

/* A "steps" control line's words after the request id (id, first, count, points): NULL
 * once the chunk is added to id's assembly, or the refusal (the assembly dropped). */
const char * fp_schedule_chunk(char ** words, int n);

/* A value word (see above) for fault id, every value it takes within [low, high] (low_open:
 * low excluded): NULL, *value its value at t = 0 and *schedule the schedule (NULL for a
 * number; the caller's, freed with free), or the refusal: out_of_bounds (the kind's own,
 * naming the value and its bounds) or what is wrong with the schedule. id's assembly is
 * gone either way. */
const char * fp_parse_value(const char * id, const char * word, double low, double high,
  int low_open, const char * out_of_bounds, double * value, struct fp_schedule ** schedule);

/* fp_parse_choice's values with the rate a value word (a number or a schedule): NULL, or
 * the refusal (nothing kept). */
const char * fp_parse_scheduled_choice(const char * id, const char * rate_word,
  const char * seed_word, const char * salt_word, double * rate,
  struct fp_schedule ** schedule, long long * seed, long long * salt);

/* Drops every assembly (the fail-safe). */
void fp_schedule_forget_all(void);

#ifdef __cplusplus
}
#endif

#endif  /* FP_SCHEDULE_H_ */
