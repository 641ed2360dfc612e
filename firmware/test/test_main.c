/* Firmware unit tests for the pure C modules, run under simavr (`make test`). The expected frames are the
   bytes Python's roverd.protocol.wire.encode produces, so a drift between the two codecs fails here. */
#include <avr/io.h>
#include <avr/interrupt.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <string.h>
#include "cobs.h"
#include "crc16.h"
#include "logic.h"
#include "minitest.h"
#include "pulse.h"
#include "quad.h"

unsigned mt_passed, mt_failed;

static int uart_putc(char c, FILE *f)
{
    (void)f;
    loop_until_bit_is_set(UCSR0A, UDRE0);
    UDR0 = (uint8_t)c;
    return 0;
}
static FILE uart_out = FDEV_SETUP_STREAM(uart_putc, NULL, _FDEV_SETUP_WRITE);

void mt_check(int ok, int line)
{
    if (ok) {
        mt_passed++;
    } else {
        mt_failed++;
        printf_P(PSTR("FAIL test_main.c:%d\n"), line);
    }
}

void mt_check_eq(long got, long want, int line)
{
    if (got == want) {
        mt_passed++;
    } else {
        mt_failed++;
        printf_P(PSTR("FAIL test_main.c:%d: got %ld, want %ld\n"), line, got, want);
    }
}

static uint8_t buf_a[304], buf_b[308], buf_c[304];

static void cobs_roundtrip(const uint8_t *src, size_t n)
{
    size_t e = cobs_encode(src, n, buf_b);
    CHECK(e <= COBS_MAX_ENCODED(n));
    CHECK(memchr(buf_b, 0, e) == NULL);
    int d = cobs_decode(buf_b, e, buf_c);
    CHECK_EQ(d, (long)n);
    CHECK(d >= 0 && memcmp(src, buf_c, n) == 0);
}

static void test_cobs(void)
{
    static const uint8_t v1[] = {0x11, 0x22, 0x00, 0x33};
    static const uint8_t e1[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    static const uint8_t v2[] = {0x00};
    static const uint8_t e2[] = {0x01, 0x01};
    size_t n = cobs_encode(v1, sizeof v1, buf_b);
    CHECK_EQ(n, sizeof e1);
    CHECK(memcmp(buf_b, e1, sizeof e1) == 0);
    n = cobs_encode(v2, sizeof v2, buf_b);
    CHECK_EQ(n, sizeof e2);
    CHECK(memcmp(buf_b, e2, sizeof e2) == 0);
    CHECK_EQ(cobs_encode(v1, 0, buf_b), 1);
    CHECK_EQ(buf_b[0], 1);

    /* every length 0..300 with a mix of zero runs, long non-zero runs (the 254-byte block) and random bytes */
    uint16_t lfsr = 0xACE1u;
    for (size_t len = 0; len <= 300; len += (len < 20 ? 1 : 7)) {
        for (size_t i = 0; i < len; i++) {
            lfsr = (uint16_t)((lfsr >> 1) ^ (-(lfsr & 1u) & 0xB400u));
            buf_a[i] = (len % 3 == 0) ? (uint8_t)(i % 255 + 1) : (uint8_t)(lfsr & ((len & 1) ? 0x03 : 0xFF));
        }
        cobs_roundtrip(buf_a, len);
    }
    memset(buf_a, 0x55, 254);
    n = cobs_encode(buf_a, 254, buf_b);
    CHECK_EQ(n, 256); /* 0xFF block + trailing empty block, as Python's cobs_encode */
    CHECK_EQ(buf_b[0], 0xFF);
    CHECK_EQ(buf_b[255], 0x01);

    static const uint8_t bad1[] = {0x05, 0x11, 0x22}; /* code runs past the end */
    static const uint8_t bad2[] = {0x03, 0x11, 0x00}; /* zero inside a block */
    static const uint8_t bad3[] = {0x00};
    CHECK_EQ(cobs_decode(bad1, sizeof bad1, buf_c), -1);
    CHECK_EQ(cobs_decode(bad2, sizeof bad2, buf_c), -1);
    CHECK_EQ(cobs_decode(bad3, sizeof bad3, buf_c), -1);
}

static void test_crc(void)
{
    CHECK_EQ(crc16_update(0xFFFF, (const uint8_t *)"123456789", 9), 0x29B1);
    CHECK_EQ(crc16_update(0xFFFF, (const uint8_t *)"A", 1), 0xB915);
    CHECK_EQ(crc16_update(0xFFFF, (const uint8_t *)"", 0), 0xFFFF);
    for (uint16_t i = 0; i < 256; i++) {
        buf_a[i] = (uint8_t)i;
    }
    CHECK_EQ(crc16_update(0xFFFF, buf_a, 256), 0x3FBD);
    /* streaming in two pieces equals one pass */
    CHECK_EQ(crc16_update(crc16_update(0xFFFF, buf_a, 100), buf_a + 100, 156), 0x3FBD);
}

static void test_quad(void)
{
    /* state = A << 1 | B; between two A edges B toggles once, so both bits change on a real step */
    static const int8_t want[16] = {0, 0, 0, -1, 0, 0, 1, 0, 0, 1, 0, 0, -1, 0, 0, 0};
    for (uint8_t prev = 0; prev < 4; prev++) {
        for (uint8_t cur = 0; cur < 4; cur++) {
            CHECK_EQ(quad_delta(prev, cur), want[prev << 2 | cur]);
        }
    }
    CHECK_EQ(quad_state(1, 0), 2);
    CHECK_EQ(quad_state(0, 1), 1);
    /* forward Gray sequence 00 -> 10 -> 11 -> 01 -> 00, sampled only at A edges: 10, 01, 10, 01 ... */
    static const uint8_t fwd_a[] = {1, 0, 1, 0, 1, 0, 1, 0};
    static const uint8_t fwd_b[] = {0, 1, 0, 1, 0, 1, 0, 1};
    int32_t count = 0;
    uint8_t prev = quad_state(0, 1); /* A low with B high: just before an A rise going forward */
    for (uint8_t i = 0; i < sizeof fwd_a; i++) {
        uint8_t cur = quad_state(fwd_a[i], fwd_b[i]);
        count += quad_delta(prev, cur);
        prev = cur;
    }
    CHECK_EQ(count, 8);
    count = 0;
    prev = quad_state(0, 0); /* reverse: A rises with B high, falls with B low */
    for (uint8_t i = 0; i < 8; i++) {
        uint8_t cur = quad_state((uint8_t)((i & 1) == 0), (uint8_t)((i & 1) == 0));
        count += quad_delta(prev, cur);
        prev = cur;
    }
    CHECK_EQ(count, -8);

    /* quad_step: equal to the table wherever the table counts; where A changed but B did not it counts the
       reversal the table drops (A xor B gives the direction) */
    for (uint8_t p = 0; p < 4; p++) {
        for (uint8_t c = 0; c < 4; c++) {
            int8_t t = quad_delta(p, c);
            int8_t s = quad_step((uint8_t)(p << 2), c);
            if (t != 0) {
                CHECK_EQ(s, t);
            } else if (((p ^ c) & 2u) == 0) {
                CHECK_EQ(s, 0); /* A did not change: a glitch, nothing to count */
            } else {
                CHECK_EQ(s, (c == 1 || c == 2) ? 1 : -1);
            }
        }
    }
    /* a random walk along the Gray code: the steps at A edges sum to (forward - reverse) A edges */
    static const uint8_t gray[4] = {0, 2, 3, 1}; /* position -> state (A << 1 | B): 00 10 11 01 */
    uint16_t lfsr = 0x1D2Bu;
    int16_t pos = 0, a_pos = 0;
    uint8_t prev4 = (uint8_t)(gray[0] << 2);
    count = 0;
    for (uint16_t i = 0; i < 2000; i++) {
        lfsr = (uint16_t)((lfsr >> 1) ^ (-(lfsr & 1u) & 0xB400u));
        int8_t dir = (lfsr & 1u) ? 1 : -1;
        uint8_t before = gray[pos & 3];
        pos += dir;
        uint8_t now = gray[pos & 3];
        if ((before ^ now) & 2u) { /* an A edge: the interrupt */
            a_pos += dir;
            count += quad_step(prev4, now);
            prev4 = (uint8_t)(now << 2);
        }
    }
    CHECK_EQ(count, a_pos);
}

static void test_pulse(void)
{
    CHECK_EQ(pulse_motor_ticks(0), 3000);       /* 1500 us */
    CHECK_EQ(pulse_motor_ticks(-1000), 2000);   /* 1000 us */
    CHECK_EQ(pulse_motor_ticks(1000), 4000);    /* 2000 us */
    CHECK_EQ(pulse_motor_ticks(250), 3250);     /* 1625 us */
    CHECK_EQ(pulse_motor_ticks(-1), 2999);      /* 1499.5 us: half-us resolution, no rounding */
    CHECK_EQ(pulse_motor_ticks(1500), 4000);    /* clamped */
    CHECK_EQ(pulse_motor_ticks(-32768), 2000);  /* clamped */
    CHECK_EQ(pulse_servo_ticks(0), 1500);       /* 750 us, right */
    CHECK_EQ(pulse_servo_ticks(90), 3000);      /* 1500 us, ahead */
    CHECK_EQ(pulse_servo_ticks(180), 4500);     /* 2250 us, left */
    CHECK_EQ(pulse_servo_ticks(255), 4500);     /* clamped */
    CHECK_EQ(pulse_servo_ticks(1), 1517);       /* 16.67 ticks per degree, rounded */
    CHECK_EQ(pulse_servo_ticks(45), 2250);
    CHECK_EQ(pulse_echo_us(1000, 1000 + 2 * 5830), 5830);
    CHECK_EQ(pulse_echo_us(0xFFFFFF00UL, 0x00000100UL), 256); /* across the 32-bit wrap */
    CHECK_EQ(pulse_echo_us(0, 200000UL), 65535);               /* saturates */
}

static void test_frames(void)
{
    /* wire.encode(Encoders(123456, -5, 70000, 7), 42) */
    static const uint8_t want_enc[] = {0x06, 0x22, 0x2a, 0x40, 0xe2, 0x01, 0x08, 0xfb, 0xff, 0xff, 0xff, 0x70,
                                       0x11, 0x01, 0x04, 0x07, 0x4b, 0xc1, 0x00};
    uint8_t p[RP_MAX_PAYLOAD], wire[FRAME_WIRE_MAX];
    put_u32(&p[RP_OFF_ENCODERS_DEVICE_MS], 123456UL);
    put_u32(&p[RP_OFF_ENCODERS_LEFT_TICKS], (uint32_t)-5L);
    put_u32(&p[RP_OFF_ENCODERS_RIGHT_TICKS], 70000UL);
    p[RP_OFF_ENCODERS_ACK_SEQ] = 7;
    uint8_t n = frame_pack(RP_FRAME_ENCODERS, 42, p, RP_LEN_ENCODERS, wire);
    CHECK_EQ(n, sizeof want_enc);
    CHECK(memcmp(wire, want_enc, sizeof want_enc) == 0);

    /* wire.encode(Hello(1, 1, 0, 0, 0xDEADBEEF, 2), 0) */
    static const uint8_t want_hello[] = {0x02, 0x21, 0x03, 0x01, 0x01, 0x01, 0x08, 0xef, 0xbe, 0xad, 0xde, 0x02,
                                         0x15, 0xee, 0x00};
    uint8_t h[RP_LEN_HELLO] = {1, 1, 0, 0, 0, 0, 0, 0, 2};
    put_u32(&h[RP_OFF_HELLO_BUILD_ID], 0xDEADBEEFUL);
    n = frame_pack(RP_FRAME_HELLO, 0, h, RP_LEN_HELLO, wire);
    CHECK_EQ(n, sizeof want_hello);
    CHECK(memcmp(wire, want_hello, sizeof want_hello) == 0);

    /* wire.encode(Motor(-1000, 250), 9) through the RX parser */
    static const uint8_t motor[] = {0x06, 0x30, 0x09, 0x18, 0xfc, 0xfa, 0x03, 0xbd, 0x7d, 0x00};
    static struct rx_parser rx;
    rx_init(&rx);
    enum rx_result r = RX_NONE;
    for (uint8_t i = 0; i < sizeof motor; i++) {
        r = rx_feed(&rx, motor[i]);
        if (i + 1u < sizeof motor) {
            CHECK_EQ(r, RX_NONE);
        }
    }
    CHECK_EQ(r, RX_FRAME);
    CHECK_EQ(rx.type, RP_FRAME_MOTOR);
    CHECK_EQ(rx.seq, 9);
    CHECK_EQ((int16_t)get_u16(&rx.payload[RP_OFF_MOTOR_LEFT_PERMILLE]), -1000);
    CHECK_EQ((int16_t)get_u16(&rx.payload[RP_OFF_MOTOR_RIGHT_PERMILLE]), 250);

    /* one flipped bit: CRC error; then the next good frame is accepted again */
    for (uint8_t i = 0; i < sizeof motor; i++) {
        r = rx_feed(&rx, i == 4 ? (uint8_t)(motor[i] ^ 0x10) : motor[i]);
    }
    CHECK_EQ(r, RX_ERR_CRC);
    for (uint8_t i = 0; i < sizeof motor; i++) {
        r = rx_feed(&rx, motor[i]);
    }
    CHECK_EQ(r, RX_FRAME);

    /* a device frame type sent to the device is a format error; so is a wrong version */
    n = frame_pack(RP_FRAME_ENCODERS, 1, p, RP_LEN_ENCODERS, wire);
    for (uint8_t i = 0; i < n; i++) {
        r = rx_feed(&rx, wire[i]);
    }
    CHECK_EQ(r, RX_ERR_FORMAT);
    n = frame_pack(RP_FRAME_MOTOR, 1, p, 3, wire); /* MOTOR with 3 payload bytes */
    for (uint8_t i = 0; i < n; i++) {
        r = rx_feed(&rx, wire[i]);
    }
    CHECK_EQ(r, RX_ERR_FORMAT);

    /* 70 non-zero bytes: one overflow, reported once, then resync on the delimiter */
    uint8_t overflows = 0;
    for (uint8_t i = 0; i < 70; i++) {
        overflows += rx_feed(&rx, 0x42) == RX_ERR_OVERFLOW;
    }
    CHECK_EQ(overflows, 1);
    CHECK_EQ(rx_feed(&rx, 0), RX_NONE);
    for (uint8_t i = 0; i < sizeof motor; i++) {
        r = rx_feed(&rx, motor[i]);
    }
    CHECK_EQ(r, RX_FRAME);
}

static void test_config_and_sweep(void)
{
    struct rover_config cfg;
    config_defaults(&cfg);
    CHECK_EQ(cfg.sweep_min_deg, 0);
    CHECK_EQ(cfg.sweep_max_deg, 180);
    CHECK_EQ(cfg.step_delay_ms, 100);
    CHECK_EQ(cfg.encoder_rate_hz, 50);
    CHECK_EQ(cfg.motor_timeout_ms, 250);

    /* Config(200, 10, 0, 5, 0, 60000) -> clamp_config: (10, 180, 1, 30, 1, 2000) */
    uint8_t p[RP_LEN_CONFIG] = {200, 10, 0, 0, 0, 0, 0, 0};
    put_u16(&p[RP_OFF_CONFIG_STEP_DELAY_MS], 5);
    put_u16(&p[RP_OFF_CONFIG_MOTOR_TIMEOUT_MS], 60000u);
    config_from_payload(&cfg, p);
    CHECK_EQ(cfg.sweep_min_deg, 10);
    CHECK_EQ(cfg.sweep_max_deg, 180);
    CHECK_EQ(cfg.step_deg, 1);
    CHECK_EQ(cfg.step_delay_ms, 30);
    CHECK_EQ(cfg.encoder_rate_hz, 1);
    CHECK_EQ(cfg.motor_timeout_ms, 2000);
    uint8_t back[RP_LEN_CONFIG_ACK];
    config_to_payload(&cfg, back);
    CHECK_EQ(back[RP_OFF_CONFIG_ACK_SWEEP_MIN_DEG], 10);
    CHECK_EQ(get_u16(&back[RP_OFF_CONFIG_ACK_MOTOR_TIMEOUT_MS]), 2000);

    /* sweep 60..100 in 15 deg steps bounces: 60 75 90 100 85 70 60 75 */
    cfg.sweep_min_deg = 60;
    cfg.sweep_max_deg = 100;
    cfg.step_deg = 15;
    static const uint8_t want[] = {75, 90, 100, 85, 70, 60, 75};
    int8_t dir = 1;
    uint8_t a = 60;
    for (uint8_t i = 0; i < sizeof want; i++) {
        a = sweep_next(a, &dir, &cfg);
        CHECK_EQ(a, want[i]);
    }
    CHECK_EQ(sweep_next(170, &dir, &cfg), 60); /* outside new limits: restart at min */
    cfg.sweep_max_deg = 60;
    CHECK_EQ(sweep_next(60, &dir, &cfg), 60); /* min == max: fixed angle */
}

int main(void)
{
    UCSR0A = _BV(U2X0);
    UBRR0 = 16;
    UCSR0B = _BV(TXEN0);
    stdout = &uart_out;
    test_cobs();
    test_crc();
    test_quad();
    test_pulse();
    test_frames();
    test_config_and_sweep();
    printf_P(PSTR("TESTS: %u passed, %u failed\n"), mt_passed, mt_failed);
    loop_until_bit_is_set(UCSR0A, TXC0);
    /* sleeping with interrupts off makes simavr exit */
    cli();
    sleep_mode();
    for (;;) {
    }
}
