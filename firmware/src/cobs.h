/* Consistent Overhead Byte Stuffing: removes every 0x00 so 0x00 can delimit frames. */
#ifndef ROVERD_COBS_H
#define ROVERD_COBS_H
#include <stddef.h>
#include <stdint.h>

/* Worst-case encoded size of n input bytes (without the 0x00 delimiter). */
#define COBS_MAX_ENCODED(n) ((n) + (n) / 254u + 1u)

/* Encode len bytes of src into dst (room for COBS_MAX_ENCODED(len)); returns the encoded length. */
size_t cobs_encode(const uint8_t *src, size_t len, uint8_t *dst);

/* Decode len bytes (no delimiter) into dst (room for len bytes); returns the decoded length or -1 if invalid. */
int cobs_decode(const uint8_t *src, size_t len, uint8_t *dst);

#endif
