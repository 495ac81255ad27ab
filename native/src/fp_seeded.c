/* See fp_seeded.h. blake2b follows RFC 7693 (unkeyed, 8-byte digest: what Python's
 * hashlib.blake2b(data, digest_size=8) computes). */
#include "fp_seeded.h"

#include <stdio.h>
#include <string.h>

#define GOLDEN_GAMMA 0x9E3779B97F4A7C15ULL
#define MIX1 0xBF58476D1CE4E5B9ULL
#define MIX2 0x94D049BB133111EBULL

uint64_t fp_mix64(uint64_t x)
{
  x += GOLDEN_GAMMA;
  x = (x ^ (x >> 30)) * MIX1;
  x = (x ^ (x >> 27)) * MIX2;
  return x ^ (x >> 31);
}

static const uint64_t blake2b_iv[8] = {
  0x6A09E667F3BCC908ULL, 0xBB67AE8584CAA73BULL, 0x3C6EF372FE94F82BULL,
  0xA54FF53A5F1D36F1ULL, 0x510E527FADE682D1ULL, 0x9B05688C2B3E6C1FULL,
  0x1F83D9ABFB41BD6BULL, 0x5BE0CD19137E2179ULL,
};

static const uint8_t blake2b_sigma[12][16] = {
  {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15},
  {14, 10, 4, 8, 9, 15, 13, 6, 1, 12, 0, 2, 11, 7, 5, 3},
  {11, 8, 12, 0, 5, 2, 15, 13, 10, 14, 3, 6, 7, 1, 9, 4},
  {7, 9, 3, 1, 13, 12, 11, 14, 2, 6, 5, 10, 4, 0, 15, 8},
  {9, 0, 5, 7, 2, 4, 10, 15, 14, 1, 11, 12, 6, 8, 3, 13},
  {2, 12, 6, 10, 0, 11, 8, 3, 4, 13, 7, 5, 15, 14, 1, 9},
  {12, 5, 1, 15, 14, 13, 4, 10, 0, 7, 6, 3, 9, 2, 8, 11},
  {13, 11, 7, 14, 12, 1, 3, 9, 5, 0, 15, 4, 8, 6, 2, 10},
  {6, 15, 14, 9, 11, 3, 0, 8, 12, 2, 13, 7, 1, 4, 10, 5},
  {10, 2, 8, 4, 7, 6, 1, 5, 15, 11, 9, 14, 3, 12, 13, 0},
  {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15},
  {14, 10, 4, 8, 9, 15, 13, 6, 1, 12, 0, 2, 11, 7, 5, 3},
};

static uint64_t rotr64(uint64_t x, unsigned n) { return (x >> n) | (x << (64 - n)); }

static uint64_t load64(const uint8_t * p)
{
  uint64_t v = 0;
  for (int i = 7; i >= 0; --i) {
    v = (v << 8) | p[i];
  }
  return v;
}

#define G(a, b, c, d, x, y) \
  do { \
    v[a] = v[a] + v[b] + (x); v[d] = rotr64(v[d] ^ v[a], 32); \
    v[c] = v[c] + v[d]; v[b] = rotr64(v[b] ^ v[c], 24); \
    v[a] = v[a] + v[b] + (y); v[d] = rotr64(v[d] ^ v[a], 16); \
    v[c] = v[c] + v[d]; v[b] = rotr64(v[b] ^ v[c], 63); \
  } while (0)

static void compress(uint64_t h[8], const uint8_t block[128], uint64_t counter, int last)
{
  uint64_t m[16];
  uint64_t v[16];
  for (int i = 0; i < 16; ++i) {
    m[i] = load64(block + 8 * i);
  }
  for (int i = 0; i < 8; ++i) {
    v[i] = h[i];
    v[i + 8] = blake2b_iv[i];
  }
  v[12] ^= counter;  /* the high word of the 128-bit counter stays 0: inputs < 2**64 bytes */
  if (last) {
    v[14] = ~v[14];
  }
  for (int r = 0; r < 12; ++r) {
    const uint8_t * s = blake2b_sigma[r];
    G(0, 4, 8, 12, m[s[0]], m[s[1]]);
    G(1, 5, 9, 13, m[s[2]], m[s[3]]);
    G(2, 6, 10, 14, m[s[4]], m[s[5]]);
    G(3, 7, 11, 15, m[s[6]], m[s[7]]);
    G(0, 5, 10, 15, m[s[8]], m[s[9]]);
    G(1, 6, 11, 12, m[s[10]], m[s[11]]);
    G(2, 7, 8, 13, m[s[12]], m[s[13]]);
    G(3, 4, 9, 14, m[s[14]], m[s[15]]);
  }
  for (int i = 0; i < 8; ++i) {
    h[i] ^= v[i] ^ v[i + 8];
  }
}

uint64_t fp_blake2b64(const uint8_t * data, size_t size)
{
  uint64_t h[8];
  memcpy(h, blake2b_iv, sizeof h);
  h[0] ^= 0x01010000ULL ^ 8ULL;  /* parameter block: digest length 8, no key, fanout/depth 1 */
  uint8_t block[128];
  uint64_t done = 0;
  while (size - done > 128) {
    compress(h, data + done, done + 128, 0);
    done += 128;
  }
  memset(block, 0, sizeof block);
  memcpy(block, data + done, size - done);
  compress(h, block, size, 1);
  return h[0];  /* the first 8 bytes of the digest, read little-endian */
}

uint64_t fp_threshold(double rate, int * all)
{
  /* int(rate * 2**64) in Python: the product is exact (a power of two), then truncated. */
  double bound = rate * 18446744073709551616.0;
  if (bound >= 18446744073709551616.0) {
    *all = 1;
    return UINT64_MAX;
  }
  *all = 0;
  return bound <= 0.0 ? 0 : (uint64_t)bound;
}

uint64_t fp_identity_base(long long seed, const char * topic, long long salt,
                          const char * stream, const char * identity, int * ok)
{
  char key[2048];
  int n = stream != NULL && stream[0] != '\0' ?
    snprintf(key, sizeof key, "%lld\x1f%s\x1f%lld\x1f%s\x1f%s", seed, topic, salt, stream,
             identity) :
    snprintf(key, sizeof key, "%lld\x1f%s\x1f%lld\x1f%s", seed, topic, salt, identity);
  if (n < 0 || (size_t)n >= sizeof key) {
    *ok = 0;
    return 0;
  }
  *ok = 1;
  return fp_blake2b64((const uint8_t *)key, (size_t)n);
}

int fp_chooses(uint64_t base, uint64_t seq, uint64_t threshold, int all)
{
  return all || fp_mix64(base ^ seq) < threshold;
}

int fp_chooses_received(uint64_t base_rx, int64_t source_timestamp, uint64_t publication_seq,
  uint64_t threshold, int all)
{
  if (all) {
    return 1;
  }
  uint64_t key = fp_mix64(base_rx ^ (uint64_t)source_timestamp);
  return fp_mix64(key ^ publication_seq) < threshold;
}
