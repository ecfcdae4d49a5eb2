/*
 * triscan-fw-simavr: the AVR image (build/avr/triscan-fw.elf) on simavr's ATmega328P, its UART on
 * an inherited file descriptor (a pty master), paced so that it never runs ahead of the wall clock
 * (on a busy machine it may fall behind). Times on the side channel are the MCU's: the start time
 * plus its cycles, so VSYNC pulses and pin changes keep their true spacing however fast it runs. The simulated board gives camera VSYNC pulses on D2 and D10 every frame period, the
 * battery on A4 and the chip's temperature; the joint and wheel encoders do not move (no
 * mechanics here). With --state FILE it writes the lines the host build writes for the laser
 * pins and the frame boundaries:  F <t>  and  L <t> <scanner> <on> <power_uw>  (CLOCK_MONOTONIC ns).
 *
 * usage: triscan-fw-simavr FIRMWARE.elf --fd N [--state FILE] [--frame-period-ns N] [--battery-v V]
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <avr_adc.h>
#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>

static int fd = -1, xon = 1;
static FILE *state;
static double battery_v = 8.2;

static long long mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void uart_out(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq, (void)param;
    uint8_t b = (uint8_t)value;
    if (write(fd, &b, 1) < 0 && errno != EAGAIN && errno != EIO)
        perror("triscan-fw-simavr: write");
}

static void uart_xon(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq, (void)value, (void)param; xon = 1; }
static void uart_xoff(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq, (void)value, (void)param; xon = 0; }

static long long mcu_ns(void);
static void laser_pin(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    if (state) {
        fprintf(state, "L %lld %d %u 1000\n", mcu_ns(), (int)(intptr_t)param, value ? 1u : 0u);
        fflush(state);
    }
}

static avr_t *avr;
static long long start_ns;


/* the MCU's clock as CLOCK_MONOTONIC ns: start + cycles at 16 MHz */
static long long mcu_ns(void) { return start_ns + (long long)(avr->cycle * 1000ull / 16ull); }

static void adc_trigger(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq, (void)param;
    union { avr_adc_mux_t mux; uint32_t v; } e = {.v = value};
    if (e.mux.kind == ADC_MUX_TEMP)
        avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_TEMP), 355); /* about 31 degC */
    else if (e.mux.src == 4)
        avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC4), (uint32_t)(battery_v * 500.0));
}

int main(int argc, char **argv)
{
    const char *elf = NULL, *state_path = NULL;
    long long period_ns = 33333333;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--fd") == 0 && i + 1 < argc)
            fd = atoi(argv[++i]);
        else if (strcmp(argv[i], "--state") == 0 && i + 1 < argc)
            state_path = argv[++i];
        else if (strcmp(argv[i], "--frame-period-ns") == 0 && i + 1 < argc)
            period_ns = atoll(argv[++i]);
        else if (strcmp(argv[i], "--battery-v") == 0 && i + 1 < argc)
            battery_v = atof(argv[++i]);
        else if (argv[i][0] != '-' && !elf)
            elf = argv[i];
        else {
            fprintf(stderr, "usage: triscan-fw-simavr FIRMWARE.elf --fd N [--state FILE] [--frame-period-ns N]"
                            " [--battery-v V]\n");
            return 2;
        }
    }
    if (!elf || fd < 0 || period_ns <= 0) {
        fprintf(stderr, "triscan-fw-simavr: give the firmware .elf and --fd N\n");
        return 2;
    }
    if (state_path && !(state = fopen(state_path, "a"))) {
        fprintf(stderr, "triscan-fw-simavr: cannot open --state %s: %s\n", state_path, strerror(errno));
        return 1;
    }
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "triscan-fw-simavr: cannot read %s\n", elf);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "triscan-fw-simavr: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    avr->frequency = 16000000;
    avr->vcc = avr->avcc = 5000; /* mV: the ADC's AVcc reference */
    avr_load_firmware(avr, &fw);
    fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    uint32_t flags = 0; /* simavr echoes UART output on its stdout unless told not to */
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);

    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), IOPORT_IRQ_PIN4), laser_pin,
                            (void *)(intptr_t)0);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), IOPORT_IRQ_PIN5), laser_pin,
                            (void *)(intptr_t)1);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER), adc_trigger, NULL);
    avr_irq_t *vsync_front = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), IOPORT_IRQ_PIN2);
    avr_irq_t *vsync_rear = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN2);

    start_ns = mono_ns();
    long long next_frame = start_ns + period_ns, next_io = 0, vsync_low = 0;
    uint8_t inbuf[256];
    int in_len = 0, in_pos = 0;
    for (;;) {
        int s = avr_run(avr);
        if (s == cpu_Done || s == cpu_Crashed) {
            fprintf(stderr, "triscan-fw-simavr: the MCU stopped (%d)\n", s);
            return 1;
        }
        if (avr->cycle < (avr_cycle_count_t)next_io)
            continue;
        next_io = (long long)avr->cycle + 1600; /* every 100 us of MCU time */
        long long now = mcu_ns(), ahead = now - mono_ns();
        if (ahead > 1000000) { /* never ahead of the wall clock */
            struct timespec ts = {0, ahead};
            nanosleep(&ts, NULL);
        }
        if (vsync_low && now >= vsync_low) {
            avr_raise_irq(vsync_front, 0);
            avr_raise_irq(vsync_rear, 0);
            vsync_low = 0;
        }
        if (now >= next_frame) { /* VSYNC: a 200 us high pulse on D2 and D10, as a few sensor rows */
            long long t = next_frame;
            avr_raise_irq(vsync_front, 1);
            avr_raise_irq(vsync_rear, 1);
            vsync_low = now + 200000;
            if (state) {
                fprintf(state, "F %lld\n", t);
                fflush(state);
            }
            next_frame += period_ns;
        }
        if (in_pos == in_len) {
            ssize_t n = read(fd, inbuf, sizeof inbuf);
            in_len = n > 0 ? (int)n : 0;
            in_pos = 0;
        }
        while (in_pos < in_len && xon)
            avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), inbuf[in_pos++]);
    }
}
