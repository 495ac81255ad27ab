/* See fp_fields.h. The edits run on a copy (the node may reuse its message): the node's
 * message serialized and deserialized into a fresh one, the edits applied by walking the
 * introspection members of its type (rosidl_typesupport_introspection_c). */
#include "fp_fields.h"

#include <errno.h>
#include <math.h>
#include <stdatomic.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <rcutils/allocator.h>
#include <rcutils/error_handling.h>
#include <rmw/serialized_message.h>
#include <rosidl_runtime_c/message_initialization.h>
#include <rosidl_runtime_c/message_type_support_struct.h>
#include <rosidl_runtime_c/string_functions.h>
#include <rosidl_typesupport_introspection_c/field_types.h>
#include <rosidl_typesupport_introspection_c/message_introspection.h>

#include "fp_faults.h"
#include "fp_forward.h"
#include "fp_seeded.h"

typedef rosidl_typesupport_introspection_c__MessageMembers members_t;
typedef rosidl_typesupport_introspection_c__MessageMember member_t;

#define INTROSPECTION "rosidl_typesupport_introspection_c"
#define INV_2_53 (1.0 / 9007199254740992.0)

double fp_fields_gaussian(uint64_t message_key, uint64_t path_hash, uint64_t index)
{
  uint64_t salt = message_key ^ path_hash;
  uint64_t h1 = fp_mix64(salt ^ (2 * index));
  uint64_t h2 = fp_mix64(salt ^ (2 * index + 1));
  double u1 = (double)((h1 >> 11) + 1) * INV_2_53;
  double u2 = (double)(h2 >> 11) * INV_2_53;
  return sqrt(-2.0 * log(u1)) * cos(2.0 * M_PI * u2);
}

/* ------------------------------------------------------------------ parsing */

static int is_path(const char * s, size_t n)
{
  if (n == 0 || n >= FP_FIELD_PATH_SIZE || !(s[0] >= 'a' && s[0] <= 'z')) {
    return 0;
  }
  for (size_t i = 0; i < n; ++i) {
    char c = s[i];
    int start = i == 0 || s[i - 1] == '.';
    if (c == '.' ? (start || i + 1 == n) :
      !((c >= 'a' && c <= 'z') || (!start && ((c >= '0' && c <= '9') || c == '_'))))
    {
      return 0;
    }
  }
  return 1;
}

static int parse_double(const char * s, double * out)
{
  char * end = NULL;
  errno = 0;
  double v = strtod(s, &end);
  if (errno != 0 || end == s || *end != '\0' || !isfinite(v)) {
    return 0;
  }
  *out = v;
  return 1;
}

static int hex_digit(char c)
{
  return c >= '0' && c <= '9' ? c - '0' : (c >= 'a' && c <= 'f' ? c - 'a' + 10 : -1);
}

static int parse_hex(const char * s, char * out, size_t size)
{
  size_t n = strlen(s);
  if (n % 2 != 0 || n / 2 >= size) {
    return 0;
  }
  for (size_t i = 0; i < n; i += 2) {
    int hi = hex_digit(s[i]), lo = hex_digit(s[i + 1]);
    if (hi < 0 || lo < 0 || (hi == 0 && lo == 0)) {
      return 0;  /* no NUL inside a string */
    }
    out[i / 2] = (char)(hi * 16 + lo);
  }
  out[n / 2] = '\0';
  return 1;
}

/* One "path=..." edit (value: the text after '='). */
static int parse_edit(const char * path, size_t path_len, char * value, struct fp_field_edit * e)
{
  if (!is_path(path, path_len)) {
    return 0;
  }
  memcpy(e->path, path, path_len);
  e->path[path_len] = '\0';
  e->path_hash = fp_blake2b64((const uint8_t *)e->path, path_len);
  if (strcmp(value, "nan") == 0) {
    e->op = FP_EDIT_NAN;
    return 1;
  }
  char * colon = strchr(value, ':');
  if (colon == NULL) {
    return 0;
  }
  *colon = '\0';
  char * arg = colon + 1;
  if (strcmp(value, "noise") == 0) {
    char * second = strchr(arg, ':');
    if (second == NULL) {
      return 0;
    }
    *second = '\0';
    e->op = FP_EDIT_NOISE;
    return parse_double(arg, &e->number) && parse_double(second + 1, &e->mean) &&
           e->number >= 0.0;
  }
  e->op = FP_EDIT_SET;
  if (strcmp(value, "f") == 0) {
    e->value = FP_VALUE_FLOAT;
    return parse_double(arg, &e->number);
  }
  if (strcmp(value, "i") == 0 || strcmp(value, "b") == 0) {
    char * end = NULL;
    errno = 0;
    e->integer = strtoll(arg, &end, 10);
    e->value = value[0] == 'i' ? FP_VALUE_INT : FP_VALUE_BOOL;
    e->number = (double)e->integer;
    return errno == 0 && end != arg && *end == '\0' &&
           (e->value == FP_VALUE_INT || e->integer == 0 || e->integer == 1);
  }
  if (strcmp(value, "s") == 0) {
    e->value = FP_VALUE_STRING;
    return parse_hex(arg, e->text, sizeof e->text);
  }
  return 0;
}

int fp_fields_parse(const char * word, struct fp_field_edits * out)
{
  char copy[2048];
  if (strlen(word) >= sizeof copy) {
    return -1;
  }
  snprintf(copy, sizeof copy, "%s", word);
  struct fp_field_edits parsed;
  memset(&parsed, 0, sizeof parsed);
  char * save = NULL;
  for (char * item = strtok_r(copy, ",", &save); item; item = strtok_r(NULL, ",", &save)) {
    char * equals = strchr(item, '=');
    if (parsed.count == FP_MAX_EDITS || equals == NULL ||
      !parse_edit(item, (size_t)(equals - item), equals + 1, &parsed.edit[parsed.count]))
    {
      return -1;
    }
    for (size_t i = 0; i < parsed.count; ++i) {
      if (strcmp(parsed.edit[i].path, parsed.edit[parsed.count].path) == 0) {
        return -1;  /* one edit per field */
      }
    }
    ++parsed.count;
  }
  if (parsed.count == 0 || word[strlen(word) - 1] == ',') {
    return -1;
  }
  *out = parsed;
  return 0;
}

/* ------------------------------------------------------------------ the type */

static const members_t * members_of(const rosidl_message_type_support_t * type_support)
{
  return fp_message_members(type_support);
}

const void * fp_message_members(const rosidl_message_type_support_t * type_support)
{
  if (type_support == NULL) {
    return NULL;
  }
  const rosidl_message_type_support_t * introspection =
    get_message_typesupport_handle(type_support, INTROSPECTION);
  if (introspection == NULL) {
    rcutils_reset_error();
    return NULL;
  }
  return (const members_t *)introspection->data;
}

static int is_integer(uint8_t type)
{
  return type == rosidl_typesupport_introspection_c__ROS_TYPE_CHAR ||
         type == rosidl_typesupport_introspection_c__ROS_TYPE_WCHAR ||
         (type >= rosidl_typesupport_introspection_c__ROS_TYPE_OCTET &&
         type <= rosidl_typesupport_introspection_c__ROS_TYPE_INT64);
}

static int is_float(uint8_t type)
{
  return type == rosidl_typesupport_introspection_c__ROS_TYPE_FLOAT ||
         type == rosidl_typesupport_introspection_c__ROS_TYPE_DOUBLE;
}

/* The member path names in members (*offset: its enclosing message's offset in the
 * outermost one); NULL with the reason in why. */
static const member_t * resolve(const members_t * members, const struct fp_field_edit * e,
  size_t * offset, char * why, size_t size)
{
  char path[FP_FIELD_PATH_SIZE];
  snprintf(path, sizeof path, "%s", e->path);
  *offset = 0;
  char * save = NULL;
  const member_t * found = NULL;
  for (char * name = strtok_r(path, ".", &save); name; name = strtok_r(NULL, ".", &save)) {
    if (found != NULL) {  /* descending into the previous part */
      if (found->type_id_ != rosidl_typesupport_introspection_c__ROS_TYPE_MESSAGE ||
        found->is_array_ || (members = members_of(found->members_)) == NULL)
      {
        snprintf(why, size, "field path %s: %s is not a message", e->path, found->name_);
        return NULL;
      }
      *offset += found->offset_;
    }
    found = NULL;
    for (uint32_t i = 0; i < members->member_count_ && found == NULL; ++i) {
      if (strcmp(members->members_[i].name_, name) == 0) {
        found = &members->members_[i];
      }
    }
    if (found == NULL) {
      snprintf(why, size, "field path %s: %s/%s has no field %s", e->path,
        members->message_namespace_, members->message_name_, name);
      return NULL;
    }
  }
  return found;
}

/* 1 if e's value fits a field of type. */
static int fits_type(const struct fp_field_edit * e, uint8_t type)
{
  if (e->op != FP_EDIT_SET) {
    return is_float(type);
  }
  switch (e->value) {
    case FP_VALUE_FLOAT:
      return is_float(type);
    case FP_VALUE_INT:
      return is_float(type) || is_integer(type);
    case FP_VALUE_BOOL:
      return type == rosidl_typesupport_introspection_c__ROS_TYPE_BOOLEAN;
    case FP_VALUE_STRING:
      return type == rosidl_typesupport_introspection_c__ROS_TYPE_STRING;
  }
  return 0;
}

int fp_fields_check_type(const struct fp_field_edits * edits,
  const rosidl_message_type_support_t * type_support, char * why, size_t size)
{
  const members_t * members = members_of(type_support);
  if (members == NULL) {
    snprintf(why, size, "the message type has no C introspection type support");
    return -1;
  }
  for (size_t i = 0; i < edits->count; ++i) {
    size_t offset = 0;
    const member_t * member = resolve(members, &edits->edit[i], &offset, why, size);
    if (member == NULL) {
      return -1;
    }
    if (!fits_type(&edits->edit[i], member->type_id_)) {
      snprintf(why, size, "field %s (type id %u): the edit does not fit its type",
        edits->edit[i].path, (unsigned)member->type_id_);
      return -1;
    }
  }
  return 0;
}

/* ------------------------------------------------------------------ editing */

static double edited_number(double value, const struct fp_field_edit * e, uint64_t key,
  size_t index)
{
  switch (e->op) {
    case FP_EDIT_NAN:
      return NAN;
    case FP_EDIT_NOISE:
      return (value + e->mean) + e->number * fp_fields_gaussian(key, e->path_hash, index);
    case FP_EDIT_SET:
      break;
  }
  return e->number;
}

#define SET_INTEGER(ctype) (*(ctype *)element = (ctype)e->integer)

static void edit_element(void * element, uint8_t type, const struct fp_field_edit * e,
  uint64_t key, size_t index)
{
  switch (type) {
    case rosidl_typesupport_introspection_c__ROS_TYPE_FLOAT:
      *(float *)element = (float)edited_number(*(float *)element, e, key, index);
      break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_DOUBLE:
      *(double *)element = edited_number(*(double *)element, e, key, index);
      break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_BOOLEAN:
      *(bool *)element = e->integer != 0;
      break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_STRING:
      (void)rosidl_runtime_c__String__assign(element, e->text);
      break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_CHAR:
    case rosidl_typesupport_introspection_c__ROS_TYPE_OCTET:
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT8: SET_INTEGER(uint8_t); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT8: SET_INTEGER(int8_t); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_WCHAR:
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT16: SET_INTEGER(uint16_t); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT16: SET_INTEGER(int16_t); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT32: SET_INTEGER(uint32_t); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT32: SET_INTEGER(int32_t); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT64: SET_INTEGER(uint64_t); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT64: SET_INTEGER(int64_t); break;
    default:
      break;
  }
}

/* Applies every edit to message (of members' type); -1 if a path does not resolve. */
static int apply(const members_t * members, void * message, const struct fp_field_edits * edits,
  uint64_t key)
{
  char why[256];
  for (size_t i = 0; i < edits->count; ++i) {
    const struct fp_field_edit * e = &edits->edit[i];
    size_t offset = 0;
    const member_t * member = resolve(members, e, &offset, why, sizeof why);
    if (member == NULL || !fits_type(e, member->type_id_)) {
      return -1;
    }
    void * field = (char *)message + offset + member->offset_;
    if (!member->is_array_) {
      edit_element(field, member->type_id_, e, key, 0);
      continue;
    }
    size_t count = member->size_function(field);
    for (size_t index = 0; index < count; ++index) {
      edit_element(member->get_function(field, index), member->type_id_, e, key, index);
    }
  }
  return 0;
}

void fp_fields_release(const rosidl_message_type_support_t * type_support, void * message)
{
  if (message == NULL) {
    return;
  }
  const members_t * members = members_of(type_support);
  if (members != NULL) {
    members->fini_function(message);
  }
  free(message);
}

/* A fresh message of members' type holding ros_message's (or serialized's) content. */
static void * copy_of(const members_t * members,
  const rosidl_message_type_support_t * type_support, const void * ros_message,
  const rmw_serialized_message_t * serialized)
{
  void * copy = calloc(1, members->size_of_);
  if (copy == NULL) {
    return NULL;
  }
  members->init_function(copy, ROSIDL_RUNTIME_C_MSG_INIT_ALL);
  rmw_serialized_message_t buffer = rmw_get_zero_initialized_serialized_message();
  rcutils_allocator_t allocator = rcutils_get_default_allocator();
  int ok = 1;
  if (serialized == NULL) {
    ok = rmw_serialized_message_init(&buffer, 0, &allocator) == RMW_RET_OK &&
      fp_real.rmw_serialize(ros_message, type_support, &buffer) == RMW_RET_OK;
    serialized = &buffer;
  }
  ok = ok && fp_real.rmw_deserialize(serialized, type_support, copy) == RMW_RET_OK;
  if (buffer.buffer != NULL && rmw_serialized_message_fini(&buffer) != RMW_RET_OK) {
    rcutils_reset_error();  /* the copy is made: only the scratch buffer leaks */
  }
  if (!ok) {
    rcutils_reset_error();
    members->fini_function(copy);
    free(copy);
    return NULL;
  }
  return copy;
}

void * fp_message_copy(const rosidl_message_type_support_t * type_support,
  const void * ros_message)
{
  const members_t * members = members_of(type_support);
  return members != NULL ? copy_of(members, type_support, ros_message, NULL) : NULL;
}

/* Applies each fault's edits to message in turn; -1 (said once) if a path does not fit. */
static int apply_all(const members_t * members, void * message, const char * topic,
  const char * node, const struct fp_field_edits * edits, const uint64_t * keys, size_t count)
{
  for (size_t i = 0; i < count; ++i) {
    if (apply(members, message, &edits[i], keys[i]) != 0) {
      /* An endpoint created after the install, of a type the paths do not fit. */
      static atomic_int said;
      if (atomic_exchange(&said, 1) == 0) {
        fprintf(stderr, "rmw_faultplane: field edits on %s do not fit the type of %s's "
          "endpoint: its messages pass unedited\n", topic, node);
      }
      return -1;
    }
  }
  return 0;
}

void * fp_fields_edited_copy(const char * topic, const char * node,
  const struct fp_message_key * key, const rosidl_message_type_support_t * type_support,
  const void * ros_message, const rmw_serialized_message_t * serialized)
{
  struct fp_field_edits edits[FP_MAX_FIELD_FAULTS];
  uint64_t keys[FP_MAX_FIELD_FAULTS];
  size_t count = fp_fields_applying(topic, node, key, edits, keys);
  if (count == 0) {
    return NULL;
  }
  const members_t * members = members_of(type_support);
  void * copy = members != NULL ? copy_of(members, type_support, ros_message, serialized) :
    NULL;
  if (copy != NULL && apply_all(members, copy, topic, node, edits, keys, count) != 0) {
    fp_fields_release(type_support, copy);
    copy = NULL;
  }
  return copy;
}

void fp_fields_edit_taken(const char * topic, const char * node,
  const struct fp_message_key * key, const rosidl_message_type_support_t * type_support,
  void * ros_message, rmw_serialized_message_t * serialized)
{
  if (ros_message == NULL && serialized == NULL) {
    return;
  }
  struct fp_field_edits edits[FP_MAX_FIELD_FAULTS];
  uint64_t keys[FP_MAX_FIELD_FAULTS];
  size_t count = fp_fields_applying(topic, node, key, edits, keys);
  const members_t * members = count > 0 ? members_of(type_support) : NULL;
  if (members == NULL) {
    return;
  }
  if (ros_message != NULL) {  /* the caller's own message: edited in place */
    (void)apply_all(members, ros_message, topic, node, edits, keys, count);
    return;
  }
  void * copy = copy_of(members, type_support, NULL, serialized);
  if (copy != NULL && apply_all(members, copy, topic, node, edits, keys, count) == 0 &&
    fp_real.rmw_serialize(copy, type_support, serialized) != RMW_RET_OK)
  {
    rcutils_reset_error();  /* the caller keeps the message as it came */
  }
  fp_fields_release(type_support, copy);
}
