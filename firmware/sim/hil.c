/* roverd hardware-in-the-loop harness: runs build/roverd.elf in simavr at 16 MHz with UART0 on a pty, drives
   the encoder lines, measures the R/C pulses, answers PING))) triggers, and is steered by one-line commands on
   stdin (replies on stdout). See firmware/sim/README.md for the command list.

   simavr 1.6 traps handled here: INT0/INT1 strict level triggering is switched off (5x faster); the pulled-up
   encoder inputs are declared "external" and their level kept in sync, or every PORTD write would pull them
   back high; uart_pty_stop() hangs, so it is never called; the MCU is held until "go" because bytes sent
   before the client opens the pty are lost; uart_pty prints to stdout, so the protocol uses a private copy of
   stdout and stdout itself goes to stderr. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_extint.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_interrupts.h"
#include "sim_irq.h"
#include "uart_pty.h"

#define F_CPU_HZ 16000000u
#define CYC_PER_US (F_CPU_HZ / 1000000u)
/* ATmega328P data-space addresses and vectors */
#define ADDR_PINB 0x23
#define ADDR_PIND 0x29
#define ADDR_MCUSR 0x54
#define VEC_INT0 1
#define VEC_INT1 2
#define MCUSR_PORF 0x01
#define MCUSR_EXTRF 0x02
#define PING_HOLDOFF_US 750u /* the PING))) raises its echo line this long after the trigger */
#define LOG_LEN 256

static avr_t *avr;
static uart_pty_t pty;
static FILE *ctl; /* the control channel: the original stdout */
static int running;
static int pace_realtime;

/* --- encoder line generators ------------------------------------------------------------------------- */

struct encoder {
    const char *name;
    int a_pin, b_pin;  /* PORTD bits */
    int vector;        /* INT0 or INT1 */
    int a, b;          /* current levels */
    double rate_eps;   /* A edges per second, signed: + is forward */
    long remaining;    /* A edges still to make; < 0 = unlimited */
    long count;        /* signed A edges made: what the firmware must count */
    double next_cycle; /* fractional cycle of the next line change */
    int armed;
    avr_cycle_count_t last_a_cycle;
};

/* right encoder: A pin 2 (PD2, INT0), B pin 4 (PD4); left: A pin 3 (PD3, INT1), B pin 7 (PD7) */
static struct encoder enc[2] = {
    {.name = "left", .a_pin = 3, .b_pin = 7, .vector = VEC_INT1, .remaining = -1},
    {.name = "right", .a_pin = 2, .b_pin = 4, .vector = VEC_INT0, .remaining = -1},
};

static void encoder_lines_publish(void)
{
    /* keep the "external" pull value equal to what we drive, so PORTD writes do not override the lines */
    uint8_t mask = 0, value = 0;
    for (int i = 0; i < 2; i++) {
        mask |= (uint8_t)((1u << enc[i].a_pin) | (1u << enc[i].b_pin));
        value |= (uint8_t)((enc[i].a << enc[i].a_pin) | (enc[i].b << enc[i].b_pin));
    }
    avr_ioport_external_t ext = {.name = 'D', .mask = mask, .value = value};
    avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('D'), &ext);
}

static void set_line(int pin, int level)
{
    avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), pin), (uint32_t)level);
}

static avr_cycle_count_t encoder_step(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)when;
    struct encoder *e = param;
    if (e->rate_eps == 0.0 || e->remaining == 0) {
        e->armed = 0;
        return 0;
    }
    int forward = e->rate_eps > 0;
    /* forward Gray order 00 -> 10 -> 11 -> 01 (A leads B); reverse 00 -> 01 -> 11 -> 10 */
    int toggle_a = forward ? (e->a == e->b) : (e->a != e->b);
    if (toggle_a) {
        e->a ^= 1;
        e->count += forward ? 1 : -1;
        if (e->remaining > 0) {
            e->remaining--;
        }
        e->last_a_cycle = avr->cycle;
    } else {
        e->b ^= 1;
    }
    encoder_lines_publish();
    set_line(toggle_a ? e->a_pin : e->b_pin, toggle_a ? e->a : e->b);
    if (e->remaining == 0) {
        e->armed = 0;
        return 0;
    }
    /* two line changes per A edge: half an A period apart, accumulated in fractional cycles */
    e->next_cycle += (double)F_CPU_HZ / (2.0 * (e->rate_eps > 0 ? e->rate_eps : -e->rate_eps));
    return (avr_cycle_count_t)e->next_cycle;
}

static void encoder_start(struct encoder *e, double rate_eps, long edges)
{
    e->rate_eps = rate_eps;
    e->remaining = edges > 0 ? edges : -1;
    if (rate_eps == 0.0) {
        avr_cycle_timer_cancel(avr, encoder_step, e);
        e->armed = 0;
        return;
    }
    avr_cycle_timer_cancel(avr, encoder_step, e);
    e->next_cycle = (double)avr->cycle + 100.0;
    avr_cycle_timer_register(avr, 100, encoder_step, e);
    e->armed = 1;
}

/* --- ISR timing from simavr's per-vector "running" IRQ -------------------------------------------------- */

struct isr_stats {
    avr_cycle_count_t entry;
    unsigned long n;
    double sum_cycles, sum_latency;
    unsigned long max_cycles, max_latency;
};
static struct isr_stats isr[2];

static void on_isr_running(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    struct encoder *e = param;
    struct isr_stats *s = &isr[e - enc];
    if (value) {
        s->entry = avr->cycle;
        unsigned long lat = (unsigned long)(avr->cycle - e->last_a_cycle);
        s->sum_latency += (double)lat;
        if (lat > s->max_latency) {
            s->max_latency = lat;
        }
    } else if (s->entry) {
        unsigned long c = (unsigned long)(avr->cycle - s->entry);
        s->n++;
        s->sum_cycles += (double)c;
        if (c > s->max_cycles) {
            s->max_cycles = c;
        }
        s->entry = 0;
    }
}

/* --- pulse measurement on pins 5 (PD5), 6 (PD6), 9 (PB1) -------------------------------------------------- */

struct pulse_pin {
    int arduino_pin;
    char port;
    int bit;
    avr_cycle_count_t rise;
    unsigned long last_width_cycles;
    avr_cycle_count_t last_rise;
    unsigned long n;
    avr_cycle_count_t log_rise[LOG_LEN];
    unsigned long log_width[LOG_LEN];
};
static struct pulse_pin pins[3] = {{.arduino_pin = 5, .port = 'D', .bit = 5},
                                   {.arduino_pin = 6, .port = 'D', .bit = 6},
                                   {.arduino_pin = 9, .port = 'B', .bit = 1}};

static void on_pulse_pin(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    struct pulse_pin *p = param;
    if (value & 1) {
        p->rise = avr->cycle;
    } else if (p->rise) {
        p->last_width_cycles = (unsigned long)(avr->cycle - p->rise);
        p->last_rise = p->rise;
        p->log_rise[p->n % LOG_LEN] = p->rise;
        p->log_width[p->n % LOG_LEN] = p->last_width_cycles;
        p->n++;
        p->rise = 0;
    }
}

/* --- PING))) on pin 11 (PB3) ---------------------------------------------------------------------------- */

static unsigned echo_us;        /* 0: never answer */
static int ping_self;           /* we are driving the line: ignore our own notifications */
static int ping_level;
static unsigned long pings;
static avr_cycle_count_t ping_rise;
static unsigned long last_trigger_cycles;

static void ping_drive(int level)
{
    ping_self = 1;
    avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 3), (uint32_t)level);
    ping_self = 0;
}

static avr_cycle_count_t echo_end(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)when;
    (void)param;
    ping_drive(0);
    return 0;
}

static avr_cycle_count_t echo_begin(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)when;
    (void)param;
    ping_drive(1);
    avr_cycle_timer_register(avr, (avr_cycle_count_t)echo_us * CYC_PER_US, echo_end, NULL);
    return 0;
}

static void on_ping_pin(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (ping_self) {
        return;
    }
    int level = value & 1;
    if (level && !ping_level) {
        ping_rise = avr->cycle;
    } else if (!level && ping_level) { /* end of the firmware's trigger pulse */
        pings++;
        last_trigger_cycles = (unsigned long)(avr->cycle - ping_rise);
        if (echo_us) {
            avr_cycle_timer_register(avr, (avr_cycle_count_t)PING_HOLDOFF_US * CYC_PER_US, echo_begin, NULL);
        }
    }
    ping_level = level;
}

/* --- UART activity into the MCU ------------------------------------------------------------------------- */

#define VEC_USART_RX 18
static avr_cycle_count_t last_rx_cycle; /* RETI of the firmware's last RX interrupt: the byte is in its buffer */
static unsigned long rx_bytes;

static void on_uart_input(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    rx_bytes++;
}

static void on_rx_isr(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (!value) {
        last_rx_cycle = avr->cycle;
    }
}

/* --- setup and reset --------------------------------------------------------------------------------- */

static void after_reset(uint8_t mcusr)
{
    /* avr_reset() drops every cycle timer and zeroes the I/O space: restore what the outside world holds */
    avr->data[ADDR_MCUSR] = mcusr;
    avr_extint_set_strict_lvl_trig(avr, 0, 0);
    avr_extint_set_strict_lvl_trig(avr, 1, 0);
    encoder_lines_publish();
    uint8_t pind = 0;
    for (int i = 0; i < 2; i++) {
        pind |= (uint8_t)((enc[i].a << enc[i].a_pin) | (enc[i].b << enc[i].b_pin));
    }
    avr->data[ADDR_PIND] = pind;
    avr->data[ADDR_PINB] = 0;
    ping_level = 0;
    for (int i = 0; i < 3; i++) {
        pins[i].rise = 0;
    }
    for (int i = 0; i < 2; i++) {
        if (enc[i].rate_eps != 0.0 && enc[i].remaining != 0) {
            encoder_start(&enc[i], enc[i].rate_eps, enc[i].remaining);
        }
    }
}

static void reply(const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    vfprintf(ctl, fmt, ap);
    va_end(ap);
    fputc('\n', ctl);
    fflush(ctl);
}

static double sim_us(void)
{
    return (double)avr->cycle / CYC_PER_US;
}

static double wall_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static double wall_run_s, wall_mark;            /* wall time spent running (not held) */
static avr_cycle_count_t pace_cycle0;
static double pace_wall0;

static void handle(char *line)
{
    char cmd[32] = "";
    double x = 0, y = 0;
    long n = 0;
    int got = sscanf(line, "%31s %lf %lf %ld", cmd, &x, &y, &n);
    if (got < 1) {
        return;
    }
    if (!strcmp(cmd, "go")) {
        if (!running) {
            running = 1;
            wall_mark = wall_s();
            pace_cycle0 = avr->cycle;
            pace_wall0 = wall_mark;
        }
        reply("ok");
    } else if (!strcmp(cmd, "hold")) {
        if (running) {
            wall_run_s += wall_s() - wall_mark;
        }
        running = 0;
        reply("ok");
    } else if (!strcmp(cmd, "edges") && got >= 3) {
        encoder_start(&enc[0], x, got >= 4 ? n : 0);
        encoder_start(&enc[1], y, got >= 4 ? n : 0);
        reply("ok");
    } else if (!strcmp(cmd, "count?")) {
        reply("count %ld %ld %d", enc[0].count, enc[1].count, (enc[0].armed || enc[1].armed) ? 1 : 0);
    } else if (!strcmp(cmd, "echo") && got >= 2) {
        echo_us = x > 0 ? (unsigned)x : 0;
        reply("ok");
    } else if (!strcmp(cmd, "pulses?")) {
        reply("pulses %.2f %.2f %.2f %.1f", pins[0].last_width_cycles / (double)CYC_PER_US,
              pins[1].last_width_cycles / (double)CYC_PER_US, pins[2].last_width_cycles / (double)CYC_PER_US,
              sim_us());
    } else if (!strcmp(cmd, "log") && got >= 2) {
        struct pulse_pin *p = NULL;
        for (int i = 0; i < 3; i++) {
            if (pins[i].arduino_pin == (int)x) {
                p = &pins[i];
            }
        }
        if (!p) {
            reply("error no pulse pin %d", (int)x);
            return;
        }
        unsigned long k = got >= 3 && y > 0 ? (unsigned long)y : 50;
        if (k > LOG_LEN) {
            k = LOG_LEN;
        }
        if (k > p->n) {
            k = p->n;
        }
        fprintf(ctl, "log %d", p->arduino_pin);
        for (unsigned long i = p->n - k; i < p->n; i++) {
            fprintf(ctl, " %.1f %.2f", (double)p->log_rise[i % LOG_LEN] / CYC_PER_US,
                    p->log_width[i % LOG_LEN] / (double)CYC_PER_US);
        }
        reply("");
    } else if (!strcmp(cmd, "rx?")) {
        reply("rx %.1f %lu", (double)last_rx_cycle / CYC_PER_US, rx_bytes);
    } else if (!strcmp(cmd, "time?")) {
        reply("time %.1f", sim_us());
    } else if (!strcmp(cmd, "pings?")) {
        reply("pings %lu %.2f", pings, last_trigger_cycles / (double)CYC_PER_US);
    } else if (!strcmp(cmd, "isr?")) {
        unsigned long nn = isr[0].n + isr[1].n;
        double mean = nn ? (isr[0].sum_cycles + isr[1].sum_cycles) / (double)nn : 0;
        double lat = nn ? (isr[0].sum_latency + isr[1].sum_latency) / (double)nn : 0;
        unsigned long mx = isr[0].max_cycles > isr[1].max_cycles ? isr[0].max_cycles : isr[1].max_cycles;
        unsigned long ml = isr[0].max_latency > isr[1].max_latency ? isr[0].max_latency : isr[1].max_latency;
        reply("isr %lu %.1f %lu %.1f %lu", nn, mean, mx, lat, ml);
    } else if (!strcmp(cmd, "speed?")) {
        double w = wall_run_s + (running ? wall_s() - wall_mark : 0);
        reply("speed %.6f %.6f", (double)avr->cycle / F_CPU_HZ, w);
    } else if (!strcmp(cmd, "pace") && got >= 2) {
        pace_realtime = x != 0;
        pace_cycle0 = avr->cycle;
        pace_wall0 = wall_s();
        reply("ok");
    } else if (!strcmp(cmd, "reset")) {
        avr_reset(avr);
        after_reset(MCUSR_EXTRF);
        reply("ok");
    } else if (!strcmp(cmd, "quit")) {
        reply("bye");
        fflush(NULL);
        _exit(0); /* not exit(): uart_pty's thread must not be joined (uart_pty_stop hangs) */
    } else {
        reply("error unknown command: %s", line);
    }
}

static char inbuf[4096];
static size_t inlen;

static void poll_control(int timeout_ms)
{
    struct pollfd pfd = {.fd = 0, .events = POLLIN};
    if (poll(&pfd, 1, timeout_ms) <= 0) {
        return;
    }
    ssize_t r = read(0, inbuf + inlen, sizeof inbuf - 1 - inlen);
    if (r <= 0) { /* the controller went away: stop */
        fflush(NULL);
        _exit(0);
    }
    inlen += (size_t)r;
    char *start = inbuf;
    char *nl;
    while ((nl = memchr(start, '\n', inlen - (size_t)(start - inbuf))) != NULL) {
        *nl = 0;
        handle(start);
        start = nl + 1;
    }
    inlen -= (size_t)(start - inbuf);
    memmove(inbuf, start, inlen);
    if (inlen == sizeof inbuf - 1) {
        inlen = 0;
    }
}

int main(int argc, char **argv)
{
    const char *elf = NULL;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--realtime")) {
            pace_realtime = 1;
        } else if (!strcmp(argv[i], "--go")) {
            running = 1;
        } else {
            elf = argv[i];
        }
    }
    if (!elf) {
        fprintf(stderr, "usage: %s [--realtime] [--go] roverd.elf\n", argv[0]);
        return 2;
    }
    ctl = fdopen(dup(1), "w");
    dup2(2, 1); /* simavr and uart_pty chatter goes to stderr */

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "cannot read %s\n", elf);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "no atmega328p core in simavr\n");
        return 1;
    }
    avr_init(avr);
    avr->log = LOG_WARNING;
    fw.frequency = F_CPU_HZ;
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU_HZ;

    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');
    /* Hold a slave fd open ourselves: when the client closes its end the master would otherwise read EIO,
       which uart_pty's thread mishandles. We never read it, so the client gets every byte. */
    int keep = open(pty.port[0].slavename, O_RDWR | O_NOCTTY);
    if (keep >= 0) {
        struct termios tio;
        tcgetattr(keep, &tio);
        cfmakeraw(&tio);
        tcsetattr(keep, TCSANOW, &tio);
    }
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), on_uart_input, NULL);
    avr_irq_t *rxv = avr_get_interrupt_irq(avr, VEC_USART_RX);
    if (rxv) {
        avr_irq_register_notify(rxv + AVR_INT_IRQ_RUNNING, on_rx_isr, NULL);
    }

    for (int i = 0; i < 3; i++) {
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(pins[i].port), pins[i].bit),
                                on_pulse_pin, &pins[i]);
    }
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 3), on_ping_pin, NULL);
    for (int i = 0; i < 2; i++) {
        avr_irq_t *v = avr_get_interrupt_irq(avr, (uint8_t)enc[i].vector);
        if (v) {
            avr_irq_register_notify(v + AVR_INT_IRQ_RUNNING, on_isr_running, &enc[i]);
        }
    }
    after_reset(MCUSR_PORF);

    reply("pty %s", pty.port[0].slavename);
    reply("ready");
    if (running) {
        wall_mark = wall_s();
        pace_cycle0 = avr->cycle;
        pace_wall0 = wall_mark;
    }

    for (;;) {
        if (!running) {
            poll_control(50);
            continue;
        }
        for (int i = 0; i < 4000; i++) {
            int state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) {
                reply("crashed %d at %.1f us", state, sim_us());
                wall_run_s += wall_s() - wall_mark;
                running = 0;
                break;
            }
        }
        poll_control(0);
        if (pace_realtime && running) {
            double ahead_s = (double)(avr->cycle - pace_cycle0) / F_CPU_HZ - (wall_s() - pace_wall0);
            if (ahead_s > 0.002) {
                usleep((useconds_t)(ahead_s * 1e6));
            }
        }
    }
}
