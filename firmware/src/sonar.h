/* PING))) on pin 11: 5 us trigger, echo timed by pin-change interrupt (the loop never waits for it). */
#ifndef ROVERD_SONAR_H
#define ROVERD_SONAR_H
#include <stdint.h>

#define SONAR_NO_ECHO_US 18500u /* the PING))) holds its echo line this long when nothing is in range */

/* Pin and PCINT3 setup. */
void sonar_init(void);

/* Send the 5 us trigger and arm the echo timing. */
void sonar_trigger(void);

/* Poll a ping; returns 1 when done with *echo_us set (0 = no echo), 0 while waiting. */
uint8_t sonar_poll(uint16_t *echo_us);

#endif
