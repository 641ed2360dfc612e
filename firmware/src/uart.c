#include <avr/interrupt.h>
#include <util/atomic.h>
#include "clock.h"
#include "uart.h"

#define RX_SIZE 128u /* 11 ms of input at 115200 baud: the main loop drains it every pass */
#define TX_SIZE 128u /* several telemetry frames */

static volatile uint8_t rx_buf[RX_SIZE], tx_buf[TX_SIZE];
static volatile uint8_t rx_head, rx_tail, tx_head, tx_tail;
static volatile uint16_t rx_lost;
static volatile uint32_t rx_delimiter_ticks;

void uart_init(void)
{
    UCSR0A = _BV(U2X0);
    UBRR0 = 16;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

ISR(USART_RX_vect)
{
    uint8_t status = UCSR0A;
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if ((status & _BV(DOR0)) && rx_lost != 0xFFFFu) {
        rx_lost++;
    }
    if (next == rx_tail) {
        if (rx_lost != 0xFFFFu) {
            rx_lost++;
        }
        return;
    }
    rx_buf[rx_head] = b;
    rx_head = next;
    if (b == 0) {
        rx_delimiter_ticks = clock_ticks_isr();
    }
}

ISR(USART_UDRE_vect)
{
    if (tx_tail == tx_head) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1u) & (TX_SIZE - 1u));
}

uint8_t uart_getc(uint8_t *byte)
{
    uint8_t tail = rx_tail;
    if (tail == rx_head) {
        return 0;
    }
    *byte = rx_buf[tail];
    rx_tail = (uint8_t)((tail + 1u) & (RX_SIZE - 1u));
    return 1;
}

uint8_t uart_write(const uint8_t *data, uint8_t n)
{
    uint8_t used = (uint8_t)((tx_head - tx_tail) & (TX_SIZE - 1u));
    if ((uint16_t)used + n > TX_SIZE - 1u) {
        return 0;
    }
    uint8_t head = tx_head;
    for (uint8_t i = 0; i < n; i++) {
        tx_buf[head] = data[i];
        head = (uint8_t)((head + 1u) & (TX_SIZE - 1u));
    }
    tx_head = head;
    UCSR0B |= _BV(UDRIE0);
    return 1;
}

uint16_t uart_rx_overflows(void)
{
    uint16_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { n = rx_lost; }
    return n;
}

uint32_t uart_last_delimiter_ticks(void)
{
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = rx_delimiter_ticks; }
    return t;
}
