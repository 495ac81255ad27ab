/* A service call's key, as faultplane_agent.service_chain.request_key makes it: the
 * request's Python repr (rosidl_generator_py's __repr__: "pkg.srv.Name_Request(f=v, ...)")
 * hashed with blake2b (8 bytes, hex), "request:<hex>". The repr is written from the C
 * introspection type support, for the field types whose Python repr it reproduces:
 * booleans, integers, floats, bytes, strings and nested messages of those. */
#ifndef FP_REQUEST_KEY_H_
#define FP_REQUEST_KEY_H_

#include <stddef.h>

#include <rmw/rmw.h>

/* "request:" and 16 hex digits, and its end. */
#define FP_REQUEST_KEY_SIZE 25

/* 0 if requests of type_support's type can be keyed (every field of a kind request_key
 * reproduces); else -1 with the reason (the field) in why. */
int fp_request_key_check(const rosidl_message_type_support_t * type_support, char * why,
  size_t size);

/* The key of request (of type_support's type) into out (FP_REQUEST_KEY_SIZE bytes): 0,
 * or -1 when its type cannot be keyed or its repr is longer than the shim keys. */
int fp_request_key(const rosidl_message_type_support_t * type_support, const void * request,
  char * out);

/* The Python repr of a message, into out (size bytes): its length, or -1 (it does not fit,
 * or a field cannot be written). For the parity test (ctypes). */
__attribute__((visibility("default"))) int fp_request_repr(
  const rosidl_message_type_support_t * type_support, const void * request, char * out,
  size_t size);

#endif  /* FP_REQUEST_KEY_H_ */
