# roverd Arduino Uno firmware: plain avr-libc C, Debian's gcc-avr. `make` builds build/roverd.elf/.hex and
# prints flash and SRAM use; `make test` runs the unit tests under simavr; `make hil` builds the harness.
MCU      := atmega328p
F_CPU    := 16000000UL
BUILD    := build
BUILD_ID ?= $(shell date +%s)
PORT     ?= /dev/arduino
FLASH_MAX := 28672
SRAM_MAX  := 1536

CC      := avr-gcc
OBJCOPY := avr-objcopy
SIZE    := avr-size
CFLAGS  := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror -ffunction-sections \
           -fdata-sections -Isrc
LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

PURE_SRC := src/cobs.c src/crc16.c src/quad.c src/pulse.c src/logic.c
FW_SRC   := $(PURE_SRC) src/main.c src/clock.c src/encoders.c src/uart.c src/sonar.c
TEST_SRC := $(PURE_SRC) test/test_main.c
HEADERS  := $(wildcard src/*.h)

SIMAVR_CFLAGS := $(shell pkg-config --cflags simavr simavrparts 2>/dev/null)
SIMAVR_LIBS   := $(shell pkg-config --libs simavr simavrparts 2>/dev/null) -lelf -lpthread -lutil

.PHONY: all test hil clean flash size

all: $(BUILD)/roverd.hex size

$(BUILD)/roverd.elf: $(FW_SRC) $(HEADERS) | $(BUILD)
	$(CC) $(CFLAGS) -DBUILD_ID=$(BUILD_ID)UL $(LDFLAGS) -o $@ $(FW_SRC)

$(BUILD)/roverd.hex: $(BUILD)/roverd.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

# Flash = .text + .data (initial values live in flash); static SRAM = .data + .bss.
size: $(BUILD)/roverd.elf
	@$(SIZE) -A $< | awk -v fmax=$(FLASH_MAX) -v smax=$(SRAM_MAX) \
	  '$$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} \
	   END{f=t+d; s=d+b; printf "flash: %d bytes (%.1f%% of 32768, limit %d)\nsram: %d bytes static (%.1f%% of 2048, limit %d)\n", \
	   f, 100*f/32768, fmax, s, 100*s/2048, smax; if (f>=fmax || s>=smax) {print "size limit exceeded"; exit 1}}'

$(BUILD)/test_firmware.elf: $(TEST_SRC) $(HEADERS) test/minitest.h | $(BUILD)
	$(CC) $(CFLAGS) -Itest $(LDFLAGS) -o $@ $(TEST_SRC)

# simavr exits 0 whatever happens: the "TESTS: N passed, M failed" line is the verdict.
test: $(BUILD)/test_firmware.elf
	@simavr -m $(MCU) -f 16000000 $< 2>&1 | tee $(BUILD)/test_firmware.log
	@grep -Eq 'TESTS: [1-9][0-9]* passed, 0 failed' $(BUILD)/test_firmware.log

hil: $(BUILD)/roverd_hil

$(BUILD)/roverd_hil: sim/hil.c | $(BUILD)
	gcc -O2 -Wall -Wextra -std=gnu11 $(SIMAVR_CFLAGS) -o $@ $< $(SIMAVR_LIBS)

# Stop the daemon first or it holds the port (and its reconnect loop would fight avrdude).
flash: $(BUILD)/roverd.hex
	-@if systemctl is-active --quiet roverd 2>/dev/null; then echo "stopping roverd"; \
	  $(if $(filter 0,$(shell id -u)),,sudo) systemctl stop roverd; fi
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)
