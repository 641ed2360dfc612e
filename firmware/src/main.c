/* roverd Arduino firmware: encoders, motor pulses with a watchdog, sonar sweep, framed serial protocol.
   The loop never blocks: every task checks its own deadline (0.5 us Timer1 ticks) and returns. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include "board.h"
#include "clock.h"
#include "encoders.h"
#include "logic.h"
#include "protocol.h"
#include "pulse.h"
#include "sonar.h"
#include "uart.h"

#define TICKS_PER_MS 2000UL
#define STATUS_PERIOD_TICKS (1000UL * TICKS_PER_MS)
#define LOOP_BUDGET_TICKS (2UL * TICKS_PER_MS) /* a pass longer than 2 ms is an overrun */

static struct rover_config cfg;
static struct rx_parser rx;
static uint8_t tx_seq;
static uint8_t ack_seq;
static uint8_t boot_reset_cause;
static uint16_t rx_crc_errors, frame_overflows, watchdog_stops, loop_overruns;
static uint8_t watchdog_tripped = 1; /* neutral from boot until the first MOTOR */
static uint32_t next_encoders_ticks, next_status_ticks, sweep_due_ticks;
static uint8_t sweep_angle_deg;
static int8_t sweep_dir = 1;
static uint8_t sweep_pinging;

static void inc_sat(uint16_t *c)
{
    if (*c != 0xFFFFu) {
        (*c)++;
    }
}

static uint8_t due(uint32_t now, uint32_t deadline)
{
    return (int32_t)(now - deadline) >= 0;
}

static void send(uint8_t type, const uint8_t *payload, uint8_t len)
{
    uint8_t wire[FRAME_WIRE_MAX];
    uint8_t n = frame_pack(type, tx_seq, payload, len, wire);
    if (!uart_write(wire, n)) {
        /* the TX ring is full: the loop produced more than the link carries; never wait for the UART.
           The seq still advances, so the host sees the gap. */
        inc_sat(&loop_overruns);
    }
    tx_seq++;
}

static void send_hello(void)
{
    uint8_t p[RP_LEN_HELLO];
    p[RP_OFF_HELLO_PROTOCOL_VERSION] = RP_PROTOCOL_VERSION;
    p[RP_OFF_HELLO_FW_MAJOR] = FW_MAJOR;
    p[RP_OFF_HELLO_FW_MINOR] = FW_MINOR;
    p[RP_OFF_HELLO_FW_PATCH] = FW_PATCH;
    put_u32(&p[RP_OFF_HELLO_BUILD_ID], (uint32_t)BUILD_ID);
    p[RP_OFF_HELLO_RESET_CAUSE] = boot_reset_cause;
    send(RP_FRAME_HELLO, p, sizeof p);
}

static void send_encoders(void)
{
    uint8_t p[RP_LEN_ENCODERS];
    int32_t l, r;
    encoders_read(&l, &r);
    put_u32(&p[RP_OFF_ENCODERS_DEVICE_MS], clock_ms());
    put_u32(&p[RP_OFF_ENCODERS_LEFT_TICKS], (uint32_t)l);
    put_u32(&p[RP_OFF_ENCODERS_RIGHT_TICKS], (uint32_t)r);
    p[RP_OFF_ENCODERS_ACK_SEQ] = ack_seq;
    send(RP_FRAME_ENCODERS, p, sizeof p);
}

/* time and counts at the trigger, so the host can place the range reading on the path (up to 22 ms before
   the frame is sent) */
static uint32_t ping_ms;
static int32_t ping_left_ticks, ping_right_ticks;

static void send_sonar(uint16_t echo_us)
{
    uint8_t p[RP_LEN_SONAR];
    put_u32(&p[RP_OFF_SONAR_DEVICE_MS], ping_ms);
    p[RP_OFF_SONAR_ANGLE_DEG] = sweep_angle_deg;
    put_u16(&p[RP_OFF_SONAR_ECHO_US], echo_us);
    put_u32(&p[RP_OFF_SONAR_LEFT_TICKS], (uint32_t)ping_left_ticks);
    put_u32(&p[RP_OFF_SONAR_RIGHT_TICKS], (uint32_t)ping_right_ticks);
    send(RP_FRAME_SONAR, p, sizeof p);
}

static uint8_t sweeping(void)
{
    return cfg.sweep_min_deg < cfg.sweep_max_deg;
}

static void send_status(void)
{
    uint8_t p[RP_LEN_STATUS];
    put_u32(&p[RP_OFF_STATUS_DEVICE_MS], clock_ms());
    put_u16(&p[RP_OFF_STATUS_RX_CRC_ERRORS], rx_crc_errors);
    uint32_t overflows = (uint32_t)uart_rx_overflows() + frame_overflows;
    put_u16(&p[RP_OFF_STATUS_RX_OVERFLOWS], overflows > 0xFFFFu ? 0xFFFFu : (uint16_t)overflows);
    put_u16(&p[RP_OFF_STATUS_WATCHDOG_STOPS], watchdog_stops);
    put_u16(&p[RP_OFF_STATUS_LOOP_OVERRUNS], loop_overruns);
    p[RP_OFF_STATUS_FLAGS] = (uint8_t)((watchdog_tripped ? RP_STATUS_FLAG_WATCHDOG : 0)
                                       | (sweeping() ? RP_STATUS_FLAG_SWEEP : 0));
    send(RP_FRAME_STATUS, p, sizeof p);
}


static void on_frame(uint32_t now)
{
    switch (rx.type) {
    case RP_FRAME_MOTOR:
        /* the timeout runs from the arrival of the frame's delimiter (or a later one, if more bytes are
           queued), not from when this loop got round to it */
        motor_set(pulse_motor_ticks((int16_t)get_u16(&rx.payload[RP_OFF_MOTOR_LEFT_PERMILLE])),
                  pulse_motor_ticks((int16_t)get_u16(&rx.payload[RP_OFF_MOTOR_RIGHT_PERMILLE])),
                  uart_last_delimiter_ticks() + (uint32_t)cfg.motor_timeout_ms * TICKS_PER_MS);
        ack_seq = rx.seq;
        watchdog_tripped = 0;
        break;
    case RP_FRAME_CONFIG: {
        uint8_t p[RP_LEN_CONFIG_ACK];
        config_from_payload(&cfg, rx.payload);
        config_to_payload(&cfg, p);
        send(RP_FRAME_CONFIG_ACK, p, sizeof p);
        next_encoders_ticks = now; /* the new rate starts now */
        break;
    }
    case RP_FRAME_HEARTBEAT: {
        uint8_t p[RP_LEN_HEARTBEAT_ACK] = {rx.seq};
        send(RP_FRAME_HEARTBEAT_ACK, p, sizeof p);
        break;
    }
    case RP_FRAME_HELLO_REQUEST:
        send_hello();
        break;
    default:
        break;
    }
}

static void poll_serial(uint32_t now)
{
    uint8_t b;
    /* bounded: at most one RX buffer per pass, so a byte flood cannot starve the other tasks */
    for (uint8_t n = 0; n < 128u && uart_getc(&b); n++) {
        switch (rx_feed(&rx, b)) {
        case RX_FRAME: on_frame(now); break;
        case RX_ERR_CRC:
        case RX_ERR_FORMAT: inc_sat(&rx_crc_errors); break; /* any corrupt frame: almost all fail the CRC */
        case RX_ERR_OVERFLOW: inc_sat(&frame_overflows); break;
        default: break;
        }
    }
}

/* The pulse interrupt enforces the deadline (clock.c); the loop only counts the stop for STATUS. */
static void poll_watchdog(void)
{
    if (!watchdog_tripped && motor_expired()) {
        watchdog_tripped = 1;
        inc_sat(&watchdog_stops);
    }
}

static void poll_encoders(uint32_t now)
{
    if (!due(now, next_encoders_ticks)) {
        return;
    }
    send_encoders();
    uint32_t period = 2000000UL / cfg.encoder_rate_hz;
    next_encoders_ticks += period;
    if (due(now, next_encoders_ticks)) { /* a whole period missed: count it and do not burst to catch up */
        inc_sat(&loop_overruns);
        next_encoders_ticks = now + period;
    }
}

static void poll_sweep(uint32_t now)
{
    uint16_t echo_us;
    if (sweep_pinging) {
        if (sonar_poll(&echo_us)) {
            send_sonar(echo_us);
            sweep_pinging = 0;
            /* move, then give the servo step_delay_ms to settle before the next ping */
            sweep_angle_deg = sweep_next(sweep_angle_deg, &sweep_dir, &cfg);
            servo_set(pulse_servo_ticks(sweep_angle_deg));
            sweep_due_ticks = now + (uint32_t)cfg.step_delay_ms * TICKS_PER_MS;
        }
    } else if (due(now, sweep_due_ticks)) {
        ping_ms = clock_ms();
        encoders_read(&ping_left_ticks, &ping_right_ticks);
        sonar_trigger();
        sweep_pinging = 1;
    }
}

int main(void)
{
    /* read and clear first: a watchdog reset flag left set would keep the watchdog on and reset again */
    boot_reset_cause = MCUSR & (RP_RESET_POWER_ON | RP_RESET_EXTERNAL | RP_RESET_BROWN_OUT | RP_RESET_WATCHDOG);
    MCUSR = 0;
    wdt_disable();

    config_defaults(&cfg);
    rx_init(&rx);
    sweep_angle_deg = cfg.sweep_min_deg;
    clock_init(pulse_servo_ticks(sweep_angle_deg));
    encoders_init();
    sonar_init();
    uart_init();
    sei();

    /* a lone delimiter first: it ends whatever partial frame the reset cut off, so the HELLO is not lost */
    static const uint8_t delimiter = 0;
    uart_write(&delimiter, 1);
    send_hello();
    uint32_t now = clock_ticks();
    next_encoders_ticks = now;
    next_status_ticks = now + STATUS_PERIOD_TICKS;
    sweep_due_ticks = now + (uint32_t)cfg.step_delay_ms * TICKS_PER_MS;

    for (;;) {
        now = clock_ticks();
        poll_serial(now);
        poll_watchdog();
        poll_encoders(now);
        poll_sweep(now);
        if (due(now, next_status_ticks)) {
            send_status();
            next_status_ticks += STATUS_PERIOD_TICKS;
        }
        if (clock_ticks() - now > LOOP_BUDGET_TICKS) {
            inc_sat(&loop_overruns);
        }
    }
}
