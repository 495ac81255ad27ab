/* Declarative field edits (corrupt_topic(fields=...)) in C: the same edits, and the same
 * noise draws, as faultplane_agent.field_edits, through the rosidl C introspection type
 * support of each publisher's type. */
#ifndef FP_FIELDS_H_
#define FP_FIELDS_H_

#include <stddef.h>
#include <stdint.h>

#include <rmw/rmw.h>

#define FP_MAX_EDITS 16
#define FP_FIELD_PATH_SIZE 201
#define FP_FIELD_TEXT_SIZE 257

enum fp_edit_op { FP_EDIT_NAN = 1, FP_EDIT_NOISE = 2, FP_EDIT_SET = 3 };
/* What a "set" edit's value is. */
enum fp_edit_value { FP_VALUE_FLOAT = 1, FP_VALUE_INT = 2, FP_VALUE_BOOL = 3, FP_VALUE_STRING = 4 };

struct fp_field_edit {
  enum fp_edit_op op;
  enum fp_edit_value value;
  char path[FP_FIELD_PATH_SIZE];
  uint64_t path_hash;  /* blake2b-64 of path (field_edits.path_hash) */
  double number;       /* float value; noise: sigma */
  double mean;         /* noise */
  long long integer;   /* int or bool value */
  char text[FP_FIELD_TEXT_SIZE];
};

struct fp_field_edits {
  size_t count;
  struct fp_field_edit edit[FP_MAX_EDITS];
};

/* Parses the relay's edit list (control.c's grammar: path=nan, path=noise:<sigma>:<mean>,
 * path=f:<number>, path=i:<int>, path=b:<0|1>, path=s:<hex of the UTF-8 bytes>, joined by
 * ","); 0, or -1 (nothing set) if anything does not parse. */
int fp_fields_parse(const char * word, struct fp_field_edits * out);

/* 0 if every edit's path names a field of type_support's type that its value fits; else
 * -1 with the reason in why. */
int fp_fields_check_type(const struct fp_field_edits * edits,
  const rosidl_message_type_support_t * type_support, char * why, size_t size);

struct fp_message_key;

/* The message node publishes in place of ros_message (or serialized): a copy with the
 * edits of topic's field faults that apply to node, keyed by key (the publisher's identity
 * and seq); NULL when none apply (or the copy failed: published as it is). Release it with
 * fp_fields_release (NULL: nothing). */
void * fp_fields_edited_copy(const char * topic, const char * node,
  const struct fp_message_key * key, const rosidl_message_type_support_t * type_support,
  const void * ros_message, const rmw_serialized_message_t * serialized);
/* The subscriber placement: a message node's subscription just took (typed, edited in
 * place, or serialized, rewritten), edited by the field faults received on topic. */
void fp_fields_edit_taken(const char * topic, const char * node,
  const struct fp_message_key * key, const rosidl_message_type_support_t * type_support,
  void * ros_message, rmw_serialized_message_t * serialized);
void fp_fields_release(const rosidl_message_type_support_t * type_support, void * message);

/* The rosidl_typesupport_introspection_c__MessageMembers of type_support's type, or NULL
 * (no C introspection support). */
const void * fp_message_members(const rosidl_message_type_support_t * type_support);

/* A fresh copy of ros_message (of type_support's type: serialized and deserialized, the
 * copy walk of the field edits) for a stage that keeps a typed message (delay_responses);
 * NULL if it cannot be made. Release it with fp_fields_release. */
void * fp_message_copy(const rosidl_message_type_support_t * type_support,
  const void * ros_message);

/* The standard normal draw of element index of the path hashed path_hash, in the message
 * keyed message_key (field_edits.gaussian, bit for bit). */
__attribute__((visibility("default"))) double fp_fields_gaussian(uint64_t message_key,
  uint64_t path_hash, uint64_t index);

#endif  /* FP_FIELDS_H_ */
