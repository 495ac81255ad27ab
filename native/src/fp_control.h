/* The control path to the relay (control.c). */
#ifndef FP_CONTROL_H_
#define FP_CONTROL_H_

/* The relay's socket (faultplane_agent.native.ENV_SOCKET). */
#define FP_ENV_SOCKET "FAULTPLANE_NATIVE_SOCKET"

/* Connects to the relay named by FP_ENV_SOCKET, once per process (at the first rmw_init),
 * and waits (boundedly) until it has the run's active faults. */
void fp_control_start(void);

/* What this process hosts, told to the relay (its agent state). sign: '+' or '-'. */
void fp_control_node(char sign, const char * name);
void fp_control_endpoint(const char * what, char sign, const char * node, const char * topic,
  const char * type, int index);

/* This host's id in Fast DDS GIDs (bytes 2-3), told to the relay, which tells the other
 * shims of the host (partitions: fp_partition.h). */
void fp_control_host(unsigned first, unsigned second);

/* The CLOCK_REALTIME instant ms from now, for pthread_cond_timedwait (the control path's
 * bounded waits: the startup sync, the tap's drain). */
struct timespec;
void fp_deadline_after_ms(long ms, struct timespec * out);

#endif  /* FP_CONTROL_H_ */
