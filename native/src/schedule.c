/* See fp_schedule.h. The assemblies of steps, keyed by fault id, are the control
 * thread's only (it reads every line): no lock. */
#include "fp_schedule.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fp_faults.h"
#include "fp_parse.h"

/* Faults whose steps may be assembling at once (the relay sends one fault's chunks and its
 * install before the next: one would do; a few leave room for a relay that interleaves). */
#define MAX_ASSEMBLIES 4

struct assembly {
  char id[FP_ID_SIZE];  /* "": a free slot */
  struct fp_schedule * schedule;  /* count: the points announced; filled: those come */
  int filled;
};

static struct assembly assemblies[MAX_ASSEMBLIES];

double fp_schedule_at(const struct fp_schedule * s, double t_s)
{
  if (s->ramp) {  /* Ramp.at */
    if (t_s >= s->over_s) {
      return s->end;
    }
    if (t_s <= 0) {
      return s->start;
    }
    return s->start + (s->end - s->start) * (t_s / s->over_s);
  }
  /* Steps.at: bisect_right over the times, minus one, at least the first */
  int low = 0, high = s->count;
  while (low < high) {
    int mid = low + (high - low) / 2;
    if (t_s < s->times[mid]) {
      high = mid;
    } else {
      low = mid + 1;
    }
  }
  return s->values[low > 0 ? low - 1 : 0];
}

static struct assembly * find(const char * id)
{
  for (int i = 0; i < MAX_ASSEMBLIES; ++i) {
    if (assemblies[i].id[0] != '\0' && strcmp(assemblies[i].id, id) == 0) {
      return &assemblies[i];
    }
  }
  return NULL;
}

static void forget(struct assembly * a)
{
  if (a != NULL) {
    free(a->schedule);
    memset(a, 0, sizeof *a);
  }
}

void fp_schedule_forget(const char * id)
{
  forget(find(id));
}

double fp_schedule_lowest(const struct fp_schedule * s)
{
  double lowest = s->ramp ? (s->start < s->end ? s->start : s->end) : s->values[0];
  for (int i = 1; !s->ramp && i < s->count; ++i) {
    lowest = s->values[i] < lowest ? s->values[i] : lowest;
  }
  return lowest;
}

void fp_schedule_forget_all(void)
{
  for (int i = 0; i < MAX_ASSEMBLIES; ++i) {
    forget(&assemblies[i]);
  }
}

/* "t:v,t:v,..." appended to a's points (times increasing, from >= 0); 0 if one does not
 * parse or would pass its count. */
static int add_points(struct assembly * a, char * points)
{
  struct fp_schedule * s = a->schedule;
  char * save = NULL;
  for (char * pair = strtok_r(points, ",", &save); pair; pair = strtok_r(NULL, ",", &save)) {
    char * colon = strchr(pair, ':');
    double t_s = 0.0, value = 0.0;
    if (colon == NULL || a->filled >= s->count) {
      return 0;
    }
    *colon = '\0';
    if (!fp_parse_number(pair, 0.0, 1e300, &t_s) || !fp_parse_number(colon + 1, -1e300, 1e300,
      &value) || (a->filled > 0 && t_s <= s->times[a->filled - 1]))
    {
      return 0;
    }
    s->times[a->filled] = t_s;
    s->values[a->filled] = value;
    a->filled += 1;
  }
  return 1;
}

/* words: id first count points */
const char * fp_schedule_chunk(char ** words, int n)
{
  long long first = -1, count = -1;
  if (n != 4) {
    return "steps takes <id> <first> <count> <points>";
  }
  struct assembly * a = find(words[0]);
  if (!fp_parse_integer(words[1], &first) || !fp_parse_integer(words[2], &count) ||
    count < 1 || count > FP_MAX_STEPS || first < 0 || first >= count)
  {
    forget(a);
    return "steps: first and count must be integers, 0 <= first < count <= 1000";
  }
  if (first == 0) {  /* a fresh assembly for the id, in its slot or a free one */
    forget(a);
    a = NULL;
    for (int i = 0; a == NULL && i < MAX_ASSEMBLIES; ++i) {
      a = assemblies[i].id[0] == '\0' ? &assemblies[i] : NULL;
    }
    if (a == NULL || strlen(words[0]) >= FP_ID_SIZE) {
      return a == NULL ? "steps: too many schedules assembling" : "bad fault id";
    }
    a->schedule = calloc(1, sizeof *a->schedule);
    if (a->schedule == NULL) {
      return "steps: out of memory";
    }
    snprintf(a->id, sizeof a->id, "%s", words[0]);
    a->schedule->count = (int)count;
  } else if (a == NULL || a->filled != first || a->schedule->count != count) {
    forget(a);
    return "steps: a chunk out of order (the fault's assembly is dropped)";
  }
  if (!add_points(a, words[3])) {
    forget(a);
    return "steps: bad points (t:v,... with times increasing, at most count)";
  }
  return NULL;
}

static int within(double v, double low, double high, int low_open)
{
  return v >= low && v <= high && !(low_open && v == low);
}

/* "ramp:<start>:<end>:<over_s>" */
static const char * parse_ramp(const char * word, struct fp_schedule * s)
{
  char copy[128];
  char * parts[3];
  int n = 0;
  if (strlen(word) >= sizeof copy) {
    return "ramp: too long";
  }
  snprintf(copy, sizeof copy, "%s", word + strlen("ramp:"));
  char * save = NULL;
  for (char * p = strtok_r(copy, ":", &save); p; p = strtok_r(NULL, ":", &save)) {
    if (n == 3) {
      return "ramp takes ramp:<start>:<end>:<over_s>";
    }
    parts[n++] = p;
  }
  if (n != 3 || !fp_parse_number(parts[0], -1e300, 1e300, &s->start) ||
    !fp_parse_number(parts[1], -1e300, 1e300, &s->end) ||
    !fp_parse_number(parts[2], 0.0, 1e300, &s->over_s) || s->over_s <= 0.0)
  {
    return "ramp takes ramp:<start>:<end>:<over_s>, over_s > 0";
  }
  s->ramp = 1;
  return NULL;
}

const char * fp_parse_value(const char * id, const char * word, double low, double high,
  int low_open, const char * out_of_bounds, double * value, struct fp_schedule ** schedule)
{
  struct assembly * a = find(id);
  *schedule = NULL;
  if (strncmp(word, "ramp:", 5) != 0 && strncmp(word, "steps:", 6) != 0) {
    forget(a);
    if (!fp_parse_number(word, low, high, value) || !within(*value, low, high, low_open)) {
      return out_of_bounds;
    }
    return NULL;
  }
  struct fp_schedule * s = NULL;
  const char * refused = NULL;
  long long count = 0;
  if (word[0] == 'r') {
    s = calloc(1, sizeof *s);
    refused = s == NULL ? "ramp: out of memory" : parse_ramp(word, s);
  } else if (a == NULL || !fp_parse_integer(word + 6, &count) || count != a->schedule->count ||
    a->filled != count)
  {
    refused = "steps: the install's points did not all come (steps lines)";
  } else {
    s = a->schedule;  /* taken over from the assembly */
    a->schedule = NULL;
  }
  forget(a);
  for (int i = 0; refused == NULL && i < (s->ramp ? 2 : s->count); ++i) {
    double v = s->ramp ? (i == 0 ? s->start : s->end) : s->values[i];
    refused = within(v, low, high, low_open) ? NULL : out_of_bounds;
  }
  if (refused != NULL) {
    free(s);
    return refused;
  }
  *value = fp_schedule_at(s, 0.0);
  *schedule = s;
  return NULL;
}

const char * fp_parse_scheduled_choice(const char * id, const char * rate_word,
  const char * seed_word, const char * salt_word, double * rate,
  struct fp_schedule ** schedule, long long * seed, long long * salt)
{
  const char * refused = fp_parse_value(id, rate_word, 0.0, 1.0, 0,
      "rate must be a number in [0, 1]", rate, schedule);
  if (refused == NULL && (!fp_parse_integer(seed_word, seed) ||
    !fp_parse_integer(salt_word, salt)))
  {
    free(*schedule);
    *schedule = NULL;
    refused = "seed and salt must be integers";
  }
  return refused;
}
