/* Pure protocol logic shared by the firmware and its unit tests: frame packing, the RX deframer, config
   clamping and the sweep. No hardware access, so it compiles for the host and for simavr tests alike. */
#ifndef ROVERD_LOGIC_H
#define ROVERD_LOGIC_H
#include <stdint.h>
#include "cobs.h"
#include "protocol.h"

#define FRAME_BODY_MAX RP_MAX_BODY
#define FRAME_WIRE_MAX (COBS_MAX_ENCODED(FRAME_BODY_MAX) + 1u)

/* Build the wire bytes (COBS, 0x00 included) of one frame into out (FRAME_WIRE_MAX); returns the length. */
uint8_t frame_pack(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t len, uint8_t *out);

/* Little-endian stores into a payload buffer. */
static inline void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static inline uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

/* What one received byte completed. */
enum rx_result {
    RX_NONE = 0,     /* frame still incomplete (or an empty frame between two delimiters) */
    RX_FRAME,        /* a valid host frame: see rx.type, rx.seq, rx.payload */
    RX_ERR_CRC,      /* CRC mismatch */
    RX_ERR_FORMAT,   /* bad COBS, short, wrong version, unknown type or wrong length */
    RX_ERR_OVERFLOW, /* more than RP_MAX_FRAME bytes before the delimiter */
};

struct rx_parser {
    uint8_t buf[RP_MAX_FRAME];
    uint8_t len;
    uint8_t overflowed; /* dropping bytes until the next delimiter */
    uint8_t type;
    uint8_t seq;
    uint8_t payload_len;
    uint8_t payload[RP_MAX_PAYLOAD];
};

/* Start (or restart) a parser. */
void rx_init(struct rx_parser *rx);

/* Feed one received byte; returns what it completed (an overflow is reported once, at its first byte). */
enum rx_result rx_feed(struct rx_parser *rx, uint8_t byte);

/* Payload length a host->device frame type must have, or -1 when the type is not one the device accepts. */
int8_t rx_payload_len(uint8_t type);

struct rover_config {
    uint8_t sweep_min_deg;
    uint8_t sweep_max_deg;
    uint8_t step_deg;
    uint16_t step_delay_ms;
    uint8_t encoder_rate_hz;
    uint16_t motor_timeout_ms;
};

/* The documented defaults. */
void config_defaults(struct rover_config *cfg);

/* Parse a CONFIG payload (RP_LEN_CONFIG bytes) and clamp it to the limits (min > max is swapped). */
void config_from_payload(struct rover_config *cfg, const uint8_t *payload);

/* Serialise a config as a CONFIG_ACK payload (RP_LEN_CONFIG_ACK bytes). */
void config_to_payload(const struct rover_config *cfg, uint8_t *payload);

/* Next sweep angle (deg) after angle, bouncing between min and max; *dir is +1 or -1 and flips at the ends. */
uint8_t sweep_next(uint8_t angle_deg, int8_t *dir, const struct rover_config *cfg);

#endif
