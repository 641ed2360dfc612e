/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout); Python: binascii.crc_hqx(d, 0xFFFF). */
#ifndef ROVERD_CRC16_H
#define ROVERD_CRC16_H
#include <stddef.h>
#include <stdint.h>

/* Continue a CRC over len bytes; start with crc = 0xFFFF. */
uint16_t crc16_update(uint16_t crc, const uint8_t *data, size_t len);

#endif
