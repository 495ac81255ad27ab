/* See fp_services.h. The intercepted service calls:
 *
 * - rmw_create_service / rmw_create_client (and destroy): the registry, announced to the
 *   relay as publishers are ("srv" servers, "cli" clients), numbered per node and service
 *   as the Python agent's registry numbers them;
 * - rmw_take_request (a server): a partition cuts the request of a client across it (the
 *   request header's "writer GUID" is, in rmw_fastrtps, the client's reply reader, a
 *   subscription of "rr/<service>Reply" on the graph), then drop_requests; a request cut or dropped is
 *   taken and the next one taken in its place, so it never reaches the server's callback
 *   and its client times out;
 * - rmw_send_response (a server): a partition cuts a response to a client across it
 *   (the request header's reply reader, mapped to the client's node), so with servers
 *   on both sides the client hears the one on its own side; then delay_responses holds
 *   the response, sent later from the delay thread;
 * - rmw_take_response (a client): a partition cuts the response when every server of
 *   the service (the "rr/<service>Reply" publishers on the graph) is across it: the
 *   response header does not name its server;
 * - rmw_send_request (a client): its calls numbered from 1 (the key of the Python
 *   agent's client-side decisions), drop_requests placed at the clients: a dropped
 *   request is not sent. */
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fp_control.h"
#include "fp_delay.h"
#include "fp_faults.h"
#include "fp_forward.h"
#include "fp_partition.h"
#include "fp_request_key.h"
#include "fp_services.h"
#include "fp_shim.h"

#define FP_EXPORT __attribute__((visibility("default")))

struct fp_service_endpoint {
  const void * handle;
  const rmw_node_t * rmw_node;
  int server;  /* 1 a server, 0 a client */
  char node[FP_NAME_SIZE];
  char service[FP_NAME_SIZE];
  char type[FP_NAME_SIZE];
  const rosidl_service_type_support_t * type_support;
  int index;
  atomic_int_fast64_t calls;  /* a client's requests, numbered from 1 */
  struct fp_service_endpoint * next;
};

static struct fp_service_endpoint * endpoints;
static pthread_rwlock_t endpoints_lock = PTHREAD_RWLOCK_INITIALIZER;

static const char * role_word(int server)
{
  return server ? "srv" : "cli";
}

static void add(const void * handle, int server, const rmw_node_t * node,
  const char * service, const rosidl_service_type_support_t * type_support)
{
  struct fp_service_endpoint * entry = calloc(1, sizeof *entry);
  if (entry == NULL) {
    return;  /* the endpoint works, unfaulted */
  }
  entry->handle = handle;
  entry->rmw_node = node;
  entry->server = server;
  entry->type_support = type_support;
  fp_node_name(node, entry->node, sizeof entry->node);
  snprintf(entry->service, sizeof entry->service, "%s", service);
  fp_type_name(FP_TYPE_DESCRIPTION(type_support), entry->type, sizeof entry->type);
  pthread_rwlock_wrlock(&endpoints_lock);
  for (struct fp_service_endpoint * p = endpoints; p != NULL; p = p->next) {
    if (p->server == server && strcmp(p->node, entry->node) == 0 &&
      strcmp(p->service, entry->service) == 0)
    {
      ++entry->index;
    }
  }
  entry->next = endpoints;
  endpoints = entry;
  pthread_rwlock_unlock(&endpoints_lock);
  fp_control_endpoint(role_word(server), '+', entry->node, entry->service, entry->type,
    entry->index);
}

static void forget(const void * handle)
{
  struct fp_service_endpoint * gone = NULL;
  pthread_rwlock_wrlock(&endpoints_lock);
  for (struct fp_service_endpoint ** p = &endpoints; *p != NULL; p = &(*p)->next) {
    if ((*p)->handle == handle) {
      gone = *p;
      *p = gone->next;
      break;
    }
  }
  pthread_rwlock_unlock(&endpoints_lock);
  if (gone != NULL) {
    fp_control_endpoint(role_word(gone->server), '-', gone->node, gone->service, gone->type,
      gone->index);
    free(gone);
  }
}

/* What a call needs of its endpoint, copied out of the registry's lock (a partition may
 * wait for the graph). 0 if handle is not known. */
struct endpoint_copy {
  const rmw_node_t * rmw_node;
  char node[FP_NAME_SIZE];
  char service[FP_NAME_SIZE];
  const rosidl_service_type_support_t * type_support;
  int64_t call;
};

static int lookup(const void * handle, struct endpoint_copy * out, int count_call)
{
  int found = 0;
  pthread_rwlock_rdlock(&endpoints_lock);
  for (struct fp_service_endpoint * p = endpoints; p != NULL; p = p->next) {
    if (p->handle == handle) {
      out->rmw_node = p->rmw_node;
      memcpy(out->node, p->node, sizeof out->node);
      memcpy(out->service, p->service, sizeof out->service);
      out->type_support = p->type_support;
      out->call = count_call ? atomic_fetch_add(&p->calls, 1) + 1 : 0;
      found = 1;
      break;
    }
  }
  pthread_rwlock_unlock(&endpoints_lock);
  return found;
}

int fp_services_check_keyable(const char * service, char * why, size_t size)
{
  int ret = 0;
  pthread_rwlock_rdlock(&endpoints_lock);
  for (struct fp_service_endpoint * p = endpoints; p != NULL && ret == 0; p = p->next) {
    if (strcmp(p->service, service) == 0 && p->type_support != NULL) {
      ret = fp_request_key_check(p->type_support->request_typesupport, why, size);
    }
  }
  pthread_rwlock_unlock(&endpoints_lock);
  return ret;
}

/* The DDS topic of a service's replies ("rr" <service> "Reply"), as the graph lists its
 * servers' writers and its clients' readers. */
static void writer_topic(const char * prefix, const char * service, const char * suffix,
  char * out, size_t size)
{
  snprintf(out, size, "%s%s%s", prefix, service, suffix);
}

/* ------------------------------------------------------------------ servers */

FP_EXPORT rmw_service_t * rmw_create_service(const rmw_node_t * node,
  const rosidl_service_type_support_t * type_support, const char * service_name,
  const rmw_qos_profile_t * qos_profile)
{
  if (fp_ensure_delegate() != 0) {
    return NULL;
  }
  rmw_service_t * service = fp_real.rmw_create_service(node, type_support, service_name,
      qos_profile);
  if (service != NULL) {
    add(service, 1, node, service->service_name, type_support);
  }
  return service;
}

FP_EXPORT rmw_ret_t rmw_destroy_service(rmw_node_t * node, rmw_service_t * service)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  forget(service);
  fp_delay_forget_endpoint(service);  /* its held responses go with it */
  return fp_real.rmw_destroy_service(node, service);
}

/* 1 if a request service just took is cut by a partition or dropped by drop_requests. */
static int request_taken_away(const rmw_service_t * service, const rmw_service_info_t * header,
  const void * request)
{
  if (fp_active_faults() == 0 && fp_partition_active() == 0) {
    return 0;
  }
  struct endpoint_copy at;
  if (!lookup(service, &at, 0)) {
    return 0;
  }
  char readers[FP_NAME_SIZE + 16];
  writer_topic("rr", at.service, "Reply", readers, sizeof readers);
  if (fp_partition_cuts_client(at.rmw_node, at.node, readers, header->request_id.writer_guid)) {
    return 1;
  }
  struct fp_call call = {.service = at.service, .node = at.node,
    .request_type = at.type_support != NULL ? at.type_support->request_typesupport : NULL,
    .request = request, .seq = header->request_id.sequence_number};
  return fp_active_faults() > 0 && fp_drop_requests_chooses(&call);
}

FP_EXPORT rmw_ret_t rmw_take_request(const rmw_service_t * service,
  rmw_service_info_t * request_header, void * ros_request, bool * taken)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  for (;;) {
    rmw_ret_t ret = fp_real.rmw_take_request(service, request_header, ros_request, taken);
    if (ret != RMW_RET_OK || !*taken || !request_taken_away(service, request_header,
      ros_request))
    {
      return ret;
    }
    *taken = false;  /* and the next one in its place */
  }
}

/* 1 if a partition cuts the response service sends for request_header's call: its
 * client (the request's reply reader) is across from the server's node. */
static int response_cut(const rmw_service_t * service, const rmw_request_id_t * request_header)
{
  struct endpoint_copy at;
  char readers[FP_NAME_SIZE + 16];
  if (!lookup(service, &at, 0)) {
    return 0;
  }
  writer_topic("rr", at.service, "Reply", readers, sizeof readers);
  return fp_partition_cuts_response(at.rmw_node, at.node, readers, request_header->writer_guid);
}

rmw_ret_t fp_service_send_response(const rmw_service_t * service,
  rmw_request_id_t * request_header, void * ros_response)
{
  if (fp_partition_active() > 0 && response_cut(service, request_header)) {
    return RMW_RET_OK;  /* never sent: its client is across (its call times out) */
  }
  return fp_real.rmw_send_response(service, request_header, ros_response);
}

FP_EXPORT rmw_ret_t rmw_send_response(const rmw_service_t * service,
  rmw_request_id_t * request_header, void * ros_response)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  struct endpoint_copy at;
  if (fp_partition_active() > 0 && response_cut(service, request_header)) {
    return RMW_RET_OK;  /* not held either: cut before delay_responses, as counted */
  }
  if (fp_active_faults() > 0 && lookup(service, &at, 0) && at.type_support != NULL &&
    fp_delay_responses_hold(service, at.node, at.type_support->response_typesupport,
    request_header, ros_response))
  {
    return RMW_RET_OK;  /* sent later by fp_service_send_response, checked again then */
  }
  return fp_real.rmw_send_response(service, request_header, ros_response);
}

/* ------------------------------------------------------------------ clients */

FP_EXPORT rmw_client_t * rmw_create_client(const rmw_node_t * node,
  const rosidl_service_type_support_t * type_support, const char * service_name,
  const rmw_qos_profile_t * qos_policies)
{
  if (fp_ensure_delegate() != 0) {
    return NULL;
  }
  rmw_client_t * client = fp_real.rmw_create_client(node, type_support, service_name,
      qos_policies);
  if (client != NULL) {
    add(client, 0, node, client->service_name, type_support);
  }
  return client;
}

FP_EXPORT rmw_ret_t rmw_destroy_client(rmw_node_t * node, rmw_client_t * client)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  forget(client);
  return fp_real.rmw_destroy_client(node, client);
}

FP_EXPORT rmw_ret_t rmw_send_request(const rmw_client_t * client, const void * ros_request,
  int64_t * sequence_id)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  struct endpoint_copy at;
  /* numbered, faulted or not, as the Python agent's calls */
  if (lookup(client, &at, 1) && fp_active_faults() > 0 && at.type_support != NULL) {
    struct fp_call call = {.service = at.service, .node = at.node,
      .request_type = at.type_support->request_typesupport, .request = ros_request,
      .seq = at.call, .sent = 1};
    if (fp_drop_requests_chooses(&call)) {
      /* Never sent: a number no response carries (the middleware's count from 1), so
       * the caller's future never completes. */
      *sequence_id = -at.call;
      return RMW_RET_OK;
    }
  }
  return fp_real.rmw_send_request(client, ros_request, sequence_id);
}

FP_EXPORT rmw_ret_t rmw_take_response(const rmw_client_t * client,
  rmw_service_info_t * request_header, void * ros_response, bool * taken)
{
  if (fp_ensure_delegate() != 0) {
    return RMW_RET_ERROR;
  }
  for (;;) {
    rmw_ret_t ret = fp_real.rmw_take_response(client, request_header, ros_response, taken);
    if (ret != RMW_RET_OK || !*taken || fp_partition_active() == 0) {
      return ret;
    }
    struct endpoint_copy at;
    char writers[FP_NAME_SIZE + 16];
    if (!lookup(client, &at, 0)) {
      return ret;
    }
    writer_topic("rr", at.service, "Reply", writers, sizeof writers);
    /* the header names no server (rmw_fastrtps leaves its writer GUID unset): cut when
     * every server of the service is across */
    if (!fp_partition_cuts_from_all(at.rmw_node, at.node, writers)) {
      return ret;
    }
    *taken = false;  /* and the next one in its place */
  }
}
