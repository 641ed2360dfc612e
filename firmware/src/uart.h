/* USART0 at 115200 baud: interrupt-driven RX and TX ring buffers. */
#ifndef ROVERD_UART_H
#define ROVERD_UART_H
#include <stdint.h>

/* Start USART0 at 115200 8N1 (U2X, UBRR 16: 117,647 baud, +2.1 %, as the Arduino core does). */
void uart_init(void);

/* Take one received byte; returns 0 when the RX buffer is empty. */
uint8_t uart_getc(uint8_t *byte);

/* Queue n bytes for sending; returns 0 (and queues nothing) when they do not fit. */
uint8_t uart_write(const uint8_t *data, uint8_t n);

/* Clock ticks (clock.h) at which the latest 0x00 frame delimiter arrived. */
uint32_t uart_last_delimiter_ticks(void);

/* Bytes lost because the RX ring or the USART's own buffer was full (saturates at 65535). */
uint16_t uart_rx_overflows(void);

#endif
