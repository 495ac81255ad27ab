/* See fp_request_key.h. The repr follows CPython's: repr(float) is the shortest decimal
 * that reads back as the same double (fixed notation for exponents in [-5, 16), else
 * "1e-05"), repr(str) picks its quote as CPython does and escapes \\, the quote, \t \n \r
 * and the other control characters (non-ASCII characters pass, as the printable ones do
 * in CPython), repr(bytes) of a byte field is b'x' / b'\xNN'. */
#include "fp_request_key.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <rosidl_runtime_c/string.h>
#include <rosidl_typesupport_introspection_c/field_types.h>
#include <rosidl_typesupport_introspection_c/message_introspection.h>

#include "fp_fields.h"
#include "fp_seeded.h"

typedef rosidl_typesupport_introspection_c__MessageMembers members_t;
typedef rosidl_typesupport_introspection_c__MessageMember member_t;

/* Past this a request is not keyed (its drop decision passes it). */
#define MAX_REPR 65536

struct text {
  char * data;
  size_t used, size;
  int failed;
};

static void put_bytes(struct text * t, const char * s, size_t n)
{
  if (t->failed) {
    return;
  }
  if (t->used + n + 1 > t->size) {
    size_t size = t->size * 2 > t->used + n + 1 ? t->size * 2 : t->used + n + 1;
    char * grown = size <= MAX_REPR ? realloc(t->data, size) : NULL;
    if (grown == NULL) {
      t->failed = 1;
      return;
    }
    t->data = grown;
    t->size = size;
  }
  memcpy(t->data + t->used, s, n);
  t->used += n;
  t->data[t->used] = '\0';
}

static void put(struct text * t, const char * s)
{
  put_bytes(t, s, strlen(s));
}

static void putf(struct text * t, const char * fmt, ...) __attribute__((format(printf, 2, 3)));
static void putf(struct text * t, const char * fmt, ...)
{
  char buffer[64];
  va_list args;
  va_start(args, fmt);
  int n = vsnprintf(buffer, sizeof buffer, fmt, args);
  va_end(args);
  if (n < 0 || (size_t)n >= sizeof buffer) {
    t->failed = 1;
    return;
  }
  put_bytes(t, buffer, (size_t)n);
}

/* repr(float): the shortest round-tripping digits, laid out as CPython's float_repr. */
static void put_float(struct text * t, double x)
{
  if (isnan(x)) {
    put(t, "nan");
    return;
  }
  if (isinf(x)) {
    put(t, x < 0 ? "-inf" : "inf");
    return;
  }
  char buffer[40];
  for (int precision = 1; precision <= 17; ++precision) {
    snprintf(buffer, sizeof buffer, "%.*e", precision - 1, x);
    if (strtod(buffer, NULL) == x) {
      break;
    }
  }
  const char * p = buffer;
  if (*p == '-') {
    put(t, "-");
    ++p;
  }
  char digits[24];
  size_t count = 0;
  for (; *p != 'e' && *p != '\0'; ++p) {
    if (*p != '.' && count < sizeof digits - 1) {
      digits[count++] = *p;
    }
  }
  while (count > 1 && digits[count - 1] == '0') {
    --count;
  }
  digits[count] = '\0';
  int exponent = *p == 'e' ? atoi(p + 1) : 0;
  int point = exponent + 1;  /* digits are 0.d1d2... x 10^point */
  if (point <= -4 || point > 16) {
    put_bytes(t, digits, 1);
    if (count > 1) {
      put(t, ".");
      put(t, digits + 1);
    }
    putf(t, "e%c%02d", exponent < 0 ? '-' : '+', abs(exponent));
  } else if (point <= 0) {
    put(t, "0.");
    for (int i = 0; i < -point; ++i) {
      put(t, "0");
    }
    put(t, digits);
  } else if ((size_t)point >= count) {
    put(t, digits);
    for (size_t i = count; i < (size_t)point; ++i) {
      put(t, "0");
    }
    put(t, ".0");
  } else {
    put_bytes(t, digits, (size_t)point);
    put(t, ".");
    put(t, digits + point);
  }
}

/* One character of a quoted repr: the escapes CPython writes (in bytes, every byte past
 * ASCII too). */
static void put_escaped(struct text * t, unsigned char c, char quote, int in_bytes)
{
  if (c == '\\' || c == (unsigned char)quote) {
    char escaped[2] = {'\\', (char)c};
    put_bytes(t, escaped, 2);
  } else if (c == '\t') {
    put(t, "\\t");
  } else if (c == '\n') {
    put(t, "\\n");
  } else if (c == '\r') {
    put(t, "\\r");
  } else if (c < 0x20 || c == 0x7f || (in_bytes && c > 0x7f)) {
    putf(t, "\\x%02x", c);
  } else {
    put_bytes(t, (const char *)&c, 1);
  }
}

static char quote_for(const char * s, size_t n)
{
  return memchr(s, '\'', n) != NULL && memchr(s, '"', n) == NULL ? '"' : '\'';
}

static void put_string(struct text * t, const rosidl_runtime_c__String * s)
{
  const char * data = s->data != NULL ? s->data : "";
  size_t n = s->data != NULL ? s->size : 0;
  char quote = quote_for(data, n);
  put_bytes(t, &quote, 1);
  for (size_t i = 0; i < n; ++i) {
    unsigned char c = (unsigned char)data[i];
    /* U+0080..U+00A0 and U+00AD (C2 xx in UTF-8) are not printable: CPython writes \xNN */
    if (c == 0xc2 && i + 1 < n && (((unsigned char)data[i + 1] >= 0x80 &&
      (unsigned char)data[i + 1] <= 0xa0) || (unsigned char)data[i + 1] == 0xad))
    {
      putf(t, "\\x%02x", (unsigned char)data[++i]);
      continue;
    }
    put_escaped(t, c, quote, 0);
  }
  put_bytes(t, &quote, 1);
}

static void put_byte(struct text * t, unsigned char c)
{
  char quote = c == '\'' ? '"' : '\'';
  put(t, "b");
  put_bytes(t, &quote, 1);
  put_escaped(t, c, quote, 1);
  put_bytes(t, &quote, 1);
}

static const members_t * members_of(const rosidl_message_type_support_t * type_support)
{
  return fp_message_members(type_support);
}

/* The reason a member cannot be written, or NULL. */
static const char * unkeyable(const member_t * m)
{
  if (m->is_array_) {
    return "an array or sequence";
  }
  switch (m->type_id_) {
    case rosidl_typesupport_introspection_c__ROS_TYPE_WSTRING:
      return "a wstring";
    case rosidl_typesupport_introspection_c__ROS_TYPE_WCHAR:
      return "a wchar";
    case rosidl_typesupport_introspection_c__ROS_TYPE_LONG_DOUBLE:
      return "a long double";
    default:
      return NULL;
  }
}

static int check(const members_t * members, char * why, size_t size, int depth)
{
  if (members == NULL || depth > 8) {
    snprintf(why, size, "the request type has no C introspection type support");
    return -1;
  }
  for (uint32_t i = 0; i < members->member_count_; ++i) {
    const member_t * m = &members->members_[i];
    const char * reason = unkeyable(m);
    if (reason != NULL) {
      snprintf(why, size, "the shim cannot key requests of %s__%s: its field %s is %s",
        members->message_namespace_, members->message_name_, m->name_, reason);
      return -1;
    }
    if (m->type_id_ == rosidl_typesupport_introspection_c__ROS_TYPE_MESSAGE &&
      check(m->members_ != NULL ? (const members_t *)m->members_->data : NULL, why, size,
      depth + 1) != 0)
    {
      return -1;
    }
  }
  return 0;
}

int fp_request_key_check(const rosidl_message_type_support_t * type_support, char * why,
  size_t size)
{
  return check(members_of(type_support), why, size, 0);
}

static void put_message(struct text * t, const members_t * members, const char * message);

static void put_member(struct text * t, const member_t * m, const char * field)
{
  switch (m->type_id_) {
    case rosidl_typesupport_introspection_c__ROS_TYPE_FLOAT:
      put_float(t, (double)*(const float *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_DOUBLE:
      put_float(t, *(const double *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_BOOLEAN:
      put(t, *(const bool *)field ? "True" : "False"); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_OCTET:
      put_byte(t, *(const uint8_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_CHAR:
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT8:
      putf(t, "%u", (unsigned)*(const uint8_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT8:
      putf(t, "%d", (int)*(const int8_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT16:
      putf(t, "%u", (unsigned)*(const uint16_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT16:
      putf(t, "%d", (int)*(const int16_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT32:
      putf(t, "%lu", (unsigned long)*(const uint32_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT32:
      putf(t, "%ld", (long)*(const int32_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_UINT64:
      putf(t, "%llu", (unsigned long long)*(const uint64_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_INT64:
      putf(t, "%lld", (long long)*(const int64_t *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_STRING:
      put_string(t, (const rosidl_runtime_c__String *)field); break;
    case rosidl_typesupport_introspection_c__ROS_TYPE_MESSAGE:
      put_message(t, (const members_t *)m->members_->data, field); break;
    default:
      t->failed = 1;
  }
}

/* "pkg.srv.Name_Request(field=value, ...)": the namespace's "__" are the module's dots. */
static void put_message(struct text * t, const members_t * members, const char * message)
{
  for (const char * c = members->message_namespace_; *c; ++c) {
    if (c[0] == '_' && c[1] == '_') {
      put(t, ".");
      ++c;
    } else {
      put_bytes(t, c, 1);
    }
  }
  put(t, ".");
  put(t, members->message_name_);
  put(t, "(");
  for (uint32_t i = 0; i < members->member_count_; ++i) {
    const member_t * m = &members->members_[i];
    if (i > 0) {
      put(t, ", ");
    }
    put(t, m->name_);
    put(t, "=");
    put_member(t, m, message + m->offset_);
  }
  put(t, ")");
}

/* The repr of request in a fresh buffer (free it), or NULL. */
static char * repr_of(const rosidl_message_type_support_t * type_support, const void * request,
  size_t * length)
{
  char why[8];
  const members_t * members = members_of(type_support);
  if (members == NULL || check(members, why, sizeof why, 0) != 0) {
    return NULL;
  }
  struct text t = {.data = malloc(256), .size = 256};
  if (t.data == NULL) {
    return NULL;
  }
  put_message(&t, members, request);
  if (t.failed) {
    free(t.data);
    return NULL;
  }
  *length = t.used;
  return t.data;
}

int fp_request_repr(const rosidl_message_type_support_t * type_support, const void * request,
  char * out, size_t size)
{
  size_t length = 0;
  char * repr = repr_of(type_support, request, &length);
  if (repr == NULL || length >= size) {
    free(repr);
    return -1;
  }
  memcpy(out, repr, length + 1);
  free(repr);
  return (int)length;
}

int fp_request_key(const rosidl_message_type_support_t * type_support, const void * request,
  char * out)
{
  size_t length = 0;
  char * repr = repr_of(type_support, request, &length);
  if (repr == NULL) {
    return -1;
  }
  uint64_t digest = fp_blake2b64((const uint8_t *)repr, length);
  free(repr);
  int n = snprintf(out, FP_REQUEST_KEY_SIZE, "request:");
  for (int i = 0; i < 8; ++i) {  /* hexdigest: the digest's bytes in order */
    n += snprintf(out + n, FP_REQUEST_KEY_SIZE - (size_t)n, "%02x",
      (unsigned)((digest >> (8 * i)) & 0xff));
  }
  return 0;
}
