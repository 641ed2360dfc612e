#include "logic.h"
#include "crc16.h"


uint8_t frame_pack(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t len, uint8_t *out)
{
    uint8_t body[FRAME_BODY_MAX];
    body[RP_OFF_HEADER] = (uint8_t)RP_HEADER_BYTE(type & RP_TYPE_MASK);
    body[1] = seq;
    for (uint8_t i = 0; i < len; i++) {
        body[2 + i] = payload[i];
    }
    uint16_t crc = crc16_update(RP_CRC_INIT, body, (size_t)(2u + len));
    put_u16(&body[2 + len], crc);
    uint8_t n = (uint8_t)cobs_encode(body, (size_t)(4u + len), out);
    out[n] = 0;
    return (uint8_t)(n + 1u);
}

void rx_init(struct rx_parser *rx)
{
    rx->len = 0;
    rx->overflowed = 0;
}

int8_t rx_payload_len(uint8_t type)
{
    switch (type) {
    case RP_FRAME_MOTOR: return RP_LEN_MOTOR;
    case RP_FRAME_CONFIG: return RP_LEN_CONFIG;
    case RP_FRAME_HEARTBEAT: return RP_LEN_HEARTBEAT;
    case RP_FRAME_HELLO_REQUEST: return RP_LEN_HELLO_REQUEST;
    default: return -1;
    }
}

static enum rx_result rx_finish(struct rx_parser *rx)
{
    uint8_t body[RP_MAX_FRAME];
    int n = cobs_decode(rx->buf, rx->len, body);
    if (n < 4) {
        return RX_ERR_FORMAT;
    }
    uint16_t crc_rx = get_u16(&body[n - 2]);
    if (crc16_update(RP_CRC_INIT, body, (size_t)(n - 2)) != crc_rx) {
        return RX_ERR_CRC;
    }
    uint8_t type = body[RP_OFF_HEADER] & RP_TYPE_MASK;
    int8_t want = rx_payload_len(type);
    if ((body[RP_OFF_HEADER] >> RP_VERSION_SHIFT) != RP_PROTOCOL_VERSION || want < 0 || n - 4 != want) {
        return RX_ERR_FORMAT;
    }
    rx->type = type;
    rx->seq = body[1];
    rx->payload_len = (uint8_t)want;
    for (uint8_t i = 0; i < (uint8_t)want; i++) {
        rx->payload[i] = body[2 + i];
    }
    return RX_FRAME;
}

enum rx_result rx_feed(struct rx_parser *rx, uint8_t byte)
{
    if (byte == 0) {
        enum rx_result r = RX_NONE;
        if (!rx->overflowed && rx->len > 0) {
            r = rx_finish(rx);
        }
        rx->len = 0;
        rx->overflowed = 0;
        return r;
    }
    if (rx->overflowed) {
        return RX_NONE;
    }
    if (rx->len >= RP_MAX_FRAME) {
        rx->overflowed = 1;
        return RX_ERR_OVERFLOW;
    }
    rx->buf[rx->len++] = byte;
    return RX_NONE;
}

void config_defaults(struct rover_config *cfg)
{
    cfg->sweep_min_deg = RP_CFG_SWEEP_MIN_DEG_DEFAULT;
    cfg->sweep_max_deg = RP_CFG_SWEEP_MAX_DEG_DEFAULT;
    cfg->step_deg = RP_CFG_STEP_DEG_DEFAULT;
    cfg->step_delay_ms = RP_CFG_STEP_DELAY_MS_DEFAULT;
    cfg->encoder_rate_hz = RP_CFG_ENCODER_RATE_HZ_DEFAULT;
    cfg->motor_timeout_ms = RP_CFG_MOTOR_TIMEOUT_MS_DEFAULT;
}

static uint16_t clamp16(uint16_t v, uint16_t lo, uint16_t hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

void config_from_payload(struct rover_config *cfg, const uint8_t *p)
{
    uint8_t a = (uint8_t)clamp16(p[RP_OFF_CONFIG_SWEEP_MIN_DEG], RP_CFG_SWEEP_MIN_DEG_MIN, RP_CFG_SWEEP_MIN_DEG_MAX);
    uint8_t b = (uint8_t)clamp16(p[RP_OFF_CONFIG_SWEEP_MAX_DEG], RP_CFG_SWEEP_MAX_DEG_MIN, RP_CFG_SWEEP_MAX_DEG_MAX);
    cfg->sweep_min_deg = a < b ? a : b;
    cfg->sweep_max_deg = a < b ? b : a;
    cfg->step_deg = (uint8_t)clamp16(p[RP_OFF_CONFIG_STEP_DEG], RP_CFG_STEP_DEG_MIN, RP_CFG_STEP_DEG_MAX);
    cfg->step_delay_ms = clamp16(get_u16(&p[RP_OFF_CONFIG_STEP_DELAY_MS]), RP_CFG_STEP_DELAY_MS_MIN, RP_CFG_STEP_DELAY_MS_MAX);
    cfg->encoder_rate_hz = (uint8_t)clamp16(p[RP_OFF_CONFIG_ENCODER_RATE_HZ], RP_CFG_ENCODER_RATE_HZ_MIN, RP_CFG_ENCODER_RATE_HZ_MAX);
    cfg->motor_timeout_ms = clamp16(get_u16(&p[RP_OFF_CONFIG_MOTOR_TIMEOUT_MS]), RP_CFG_MOTOR_TIMEOUT_MS_MIN, RP_CFG_MOTOR_TIMEOUT_MS_MAX);
}

void config_to_payload(const struct rover_config *cfg, uint8_t *p)
{
    p[RP_OFF_CONFIG_ACK_SWEEP_MIN_DEG] = cfg->sweep_min_deg;
    p[RP_OFF_CONFIG_ACK_SWEEP_MAX_DEG] = cfg->sweep_max_deg;
    p[RP_OFF_CONFIG_ACK_STEP_DEG] = cfg->step_deg;
    put_u16(&p[RP_OFF_CONFIG_ACK_STEP_DELAY_MS], cfg->step_delay_ms);
    p[RP_OFF_CONFIG_ACK_ENCODER_RATE_HZ] = cfg->encoder_rate_hz;
    put_u16(&p[RP_OFF_CONFIG_ACK_MOTOR_TIMEOUT_MS], cfg->motor_timeout_ms);
}

uint8_t sweep_next(uint8_t angle_deg, int8_t *dir, const struct rover_config *cfg)
{
    int16_t lo = cfg->sweep_min_deg;
    int16_t hi = cfg->sweep_max_deg;
    if (lo >= hi) {
        return (uint8_t)lo;
    }
    int16_t a = angle_deg;
    if (a < lo || a > hi) { /* the limits changed under us: restart from the low end */
        *dir = 1;
        return (uint8_t)lo;
    }
    a += (int16_t)(*dir) * (int16_t)cfg->step_deg;
    if (a >= hi) {
        a = hi;
        *dir = -1;
    } else if (a <= lo) {
        a = lo;
        *dir = 1;
    }
    return (uint8_t)a;
}
