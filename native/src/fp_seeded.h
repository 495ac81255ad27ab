/* The seeded per-message choice of faultplane_agent.seeded, bit for bit: the base of a
 * publisher is blake2b-64 of "seed\x1ftopic\x1fsalt[\x1fstream]\x1fidentity" (the parts
 * joined as Python's "\x1f".join(map(str, parts))), message n is chosen when
 * splitmix64's finaliser of (base ^ n) is below int(rate * 2**64). */
#ifndef FP_SEEDED_H_
#define FP_SEEDED_H_

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* splitmix64's finaliser (seeded.mix64). */
__attribute__((visibility("default"))) uint64_t fp_mix64(uint64_t x);

/* blake2b with an 8-byte digest of data, read little-endian (seeded._base). */
__attribute__((visibility("default"))) uint64_t fp_blake2b64(const uint8_t * data, size_t size);

/* The threshold of a rate (seeded.threshold); *all is set when every draw is below it
 * (a rate of 1.0 gives 2**64, which no uint64 holds). */
__attribute__((visibility("default"))) uint64_t fp_threshold(double rate, int * all);

/* The base of identity's draws for a fault (seed, topic, salt, stream ("" for drop)):
 * seeded.SeededChoice.identity_base. Returns 0 and sets *ok to 0 if the key is too long. */
__attribute__((visibility("default"))) uint64_t fp_identity_base(long long seed, const char * topic, long long salt,
                          const char * stream, const char * identity, int * ok);

/* 1 if message seq of a publisher whose base is base is chosen at rate's threshold. */
__attribute__((visibility("default"))) int fp_chooses(uint64_t base, uint64_t seq, uint64_t threshold, int all);

/* At a subscriber (seeded.SeededChoice.chooses_received): base_rx is the identity base of
 * "rx"; the message is keyed by its source timestamp and publication sequence number. */
__attribute__((visibility("default"))) int fp_chooses_received(uint64_t base_rx,
  int64_t source_timestamp, uint64_t publication_seq, uint64_t threshold, int all);

#ifdef __cplusplus
}
#endif

#endif  /* FP_SEEDED_H_ */
