/* A minimal test runner for avr-gcc builds run under simavr: results go to USART0, which simavr prints. */
#ifndef ROVERD_MINITEST_H
#define ROVERD_MINITEST_H
#include <stdio.h>

extern unsigned mt_passed, mt_failed;

/* Record one check; on failure print the line (the expression text would not fit in 2 KB of SRAM). */
#define CHECK(cond) mt_check((cond), __LINE__)
#define CHECK_EQ(a, b) mt_check_eq((long)(a), (long)(b), __LINE__)

void mt_check(int ok, int line);
void mt_check_eq(long got, long want, int line);

#endif
