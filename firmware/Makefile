# triscan reference firmware (docs/mcu-protocol.md): `make` builds the host and the AVR images,
# `make test` builds and runs the C unit tests. BUILD=DIR puts every output under DIR.
#   host: $(BUILD)/host/triscan-fw-host      the firmware on simulated hardware (tests, simulator)
#   avr:  $(BUILD)/avr/triscan-fw.elf .hex   ATmega328P at 16 MHz; $(BUILD)/avr/size.txt flash and RAM
#   make avr AVR_DEFS=-DFW_NO_VSYNC          for a UVC webcam (no VSYNC wire)
#   simavr: $(BUILD)/simavr/triscan-fw-simavr runs the AVR image on simavr over a pty (optional)
BUILD ?= build
CC ?= cc
AVR_CC ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
AVR_SIZE ?= avr-size
MCU ?= atmega328p
F_CPU ?= 16000000UL
AVR_DEFS ?=
GOLDEN ?= ../tests/data/mcu

WARN = -std=c99 -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion -Werror
CORE = src/fw.c src/proto.c
HEADERS = src/fw.h src/proto.h src/hal.h
HOST_CFLAGS = $(WARN) -O2 -g
AVR_CFLAGS = $(WARN) -Os -mmcu=$(MCU) -DF_CPU=$(F_CPU) $(AVR_DEFS) -ffunction-sections -fdata-sections

.PHONY: all host avr simavr test clean
all: host avr

host: $(BUILD)/host/triscan-fw-host $(BUILD)/host/triscan-fw-decode

$(BUILD)/host/triscan-fw-host: src/host.c $(CORE) $(HEADERS)
	@mkdir -p $(@D)
	$(CC) $(HOST_CFLAGS) -Isrc -o $@ src/host.c $(CORE) -lm

$(BUILD)/host/triscan-fw-decode: tests/decode.c src/proto.c src/proto.h
	@mkdir -p $(@D)
	$(CC) $(HOST_CFLAGS) -Isrc -o $@ tests/decode.c src/proto.c

$(BUILD)/host/test_fw: tests/test_fw.c $(CORE) $(HEADERS)
	@mkdir -p $(@D)
	$(CC) $(HOST_CFLAGS) -Isrc -o $@ tests/test_fw.c src/proto.c -lm

test: $(BUILD)/host/test_fw
	$(BUILD)/host/test_fw $(GOLDEN)

avr: $(BUILD)/avr/triscan-fw.hex $(BUILD)/avr/size.txt

$(BUILD)/avr/triscan-fw.elf: src/avr.c $(CORE) $(HEADERS)
	@command -v $(AVR_CC) >/dev/null 2>&1 || { echo "make: $(AVR_CC) not found (Debian/Ubuntu: sudo apt-get install -y gcc-avr avr-libc)" >&2; exit 1; }
	@mkdir -p $(@D)
	$(AVR_CC) $(AVR_CFLAGS) -Isrc -Wl,--gc-sections -o $@ src/avr.c $(CORE) -lm

$(BUILD)/avr/triscan-fw.hex: $(BUILD)/avr/triscan-fw.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

$(BUILD)/avr/size.txt: $(BUILD)/avr/triscan-fw.elf
	$(AVR_SIZE) -C --mcu=$(MCU) $< > $@
	@cat $@

simavr: $(BUILD)/simavr/triscan-fw-simavr avr

$(BUILD)/simavr/triscan-fw-simavr: sim/simavr_run.c
	@pkg-config --exists simavr libelf 2>/dev/null || { echo "make: simavr's library not found (Debian/Ubuntu: sudo apt-get install -y simavr libsimavr-dev libelf-dev pkg-config)" >&2; exit 1; }
	@mkdir -p $(@D)
	$(CC) $(WARN) -Wno-pedantic -O2 $$(pkg-config --cflags-only-I simavr | sed 's/-I/-isystem /g') -o $@ $< $$(pkg-config --libs simavr) -lelf

clean:
	rm -rf $(BUILD)
