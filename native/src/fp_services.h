/* Services in a native process (services.c): the servers and clients, announced to the
 * relay as "srv|cli <+|-> <node> <service> <type> <index>" (placement sees them), and the
 * request and response calls, where the service kinds (drop_requests.c,
 * delay_responses.c) and partitions (partition.c) act. */
#ifndef FP_SERVICES_H_
#define FP_SERVICES_H_

#include <stdint.h>

#include <rmw/rmw.h>

/* What a service kind's stage sees of one call. */
struct fp_call {
  const char * service;  /* the service's name */
  const char * node;     /* the server's (or client's) node */
  const rosidl_message_type_support_t * request_type;
  const void * request;
  int64_t seq;           /* the request's sequence number (a client: its calls from 1) */
  int sent;              /* 1 at a client (before it sends), 0 at a server (taken) */
};

/* drop_requests (drop_requests.c): 1 if a fault drops the call (counted once, by the
 * first that chooses it; every fault visited counts it seen). */
int fp_drop_requests_chooses(const struct fp_call * call);

/* 0 if every server and client of service in this process has a request type the shim
 * can key (fp_request_key.h); else -1 with the reason in why (drop_requests' install). */
int fp_services_check_keyable(const char * service, char * why, size_t size);

/* delay_responses (delay_responses.c): 1 if the response was taken (held, to be sent from
 * the delay thread; or dropped, its service's line full), 0 to send it now. */
int fp_delay_responses_hold(const rmw_service_t * service, const char * node,
  const rosidl_message_type_support_t * response_type, const rmw_request_id_t * header,
  const void * response);

/* Sends a response service's server gave for request_header's call, unless a partition
 * open now cuts it (its client across): a response delay_responses held is checked when
 * it is sent, as a fresh one is. */
rmw_ret_t fp_service_send_response(const rmw_service_t * service,
  rmw_request_id_t * request_header, void * ros_response);

#endif  /* FP_SERVICES_H_ */
