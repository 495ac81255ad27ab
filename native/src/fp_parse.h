/* The numbers of a control line (control.c and the kinds' install functions): the whole
 * word, nothing around it. */
#ifndef FP_PARSE_H_
#define FP_PARSE_H_

/* 1 and *out if s is a finite decimal number in [low, high]; 0 otherwise. */
int fp_parse_number(const char * s, double low, double high, double * out);

/* 1 and *out if s is a decimal integer that fits a long long; 0 otherwise. */
int fp_parse_integer(const char * s, long long * out);

/* A seeded choice's values (drop, duplicate, reorder): NULL, or the refusal naming the
 * first that is not a rate in [0, 1] or an integer seed and salt. */
const char * fp_parse_choice(const char * rate_word, const char * seed_word,
  const char * salt_word, double * rate, long long * seed, long long * salt);

#endif  /* FP_PARSE_H_ */
