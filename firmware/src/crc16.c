#include "crc16.h"

uint16_t crc16_update(uint16_t crc, const uint8_t *data, size_t len)
{
    /* Bytewise shift form without a table: 256 words of table would cost 512 B of flash for a link that
       carries ~1 kB/s, and this runs in the main loop, never in an ISR. */
    for (size_t i = 0; i < len; i++) {
        uint16_t x = (uint8_t)((crc >> 8) ^ data[i]);
        x ^= x >> 4;
        crc = (uint16_t)((crc << 8) ^ (x << 12) ^ (x << 5) ^ x);
    }
    return crc;
}
