#include "quad.h"

/* In SRAM, not PROGMEM: an LD is one cycle cheaper than an LPM in the encoder ISR and it is only 16 bytes. */
const int8_t quad_table[16] = {0, 0, 0, -1, 0, 0, 1, 0, 0, 1, 0, 0, -1, 0, 0, 0};
