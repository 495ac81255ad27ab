/* See fp_parse.h. */
#include "fp_parse.h"

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* Decimal digits, a point, an exponent and signs only: the relay writes repr()s; strtod
 * alone would take hexadecimal, "inf" and "nan" too. */
static int decimal(const char * s)
{
  return s[0] != '\0' && strspn(s, "0123456789.eE+-") == strlen(s);
}

int fp_parse_number(const char * s, double low, double high, double * out)
{
  if (!decimal(s)) {
    return 0;
  }
  char * end = NULL;
  errno = 0;
  double v = strtod(s, &end);
  if (errno != 0 || end == s || *end != '\0' || !isfinite(v) || v < low || v > high) {
    return 0;
  }
  *out = v;
  return 1;
}

int fp_parse_integer(const char * s, long long * out)
{
  char * end = NULL;
  errno = 0;
  long long v = strtoll(s, &end, 10);
  if (errno != 0 || end == s || *end != '\0') {
    return 0;
  }
  *out = v;
  return 1;
}

const char * fp_parse_choice(const char * rate_word, const char * seed_word,
  const char * salt_word, double * rate, long long * seed, long long * salt)
{
  if (!fp_parse_number(rate_word, 0.0, 1.0, rate)) {
    return "rate must be a number in [0, 1]";
  }
  if (!fp_parse_integer(seed_word, seed) || !fp_parse_integer(salt_word, salt)) {
    return "seed and salt must be integers";
  }
  return NULL;
}
