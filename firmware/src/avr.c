/*
 * AVR build: the firmware core on an ATmega328P at 16 MHz (Arduino Uno / Nano class), no
 * Arduino core. Pins (Arduino names; docs/hardware.md has the wiring table):
 *   D0/D1  UART RX/TX, 115200 Bd 8N1          D2 (INT0)    VSYNC of the front camera
 *   D10 (PCINT2) VSYNC of the rear camera     D4, D5       front, rear laser enable
 *   D9 (OC1A) joint servo, 50 Hz PWM           A0/A1        joint encoder A/B (0.1 degree/count)
 *   D11 (OC2A) left motor PWM, D12 its dir     A2/A3        left wheel encoder A/B
 *   D3 (OC2B) right motor PWM, D8 its dir      D6/D7        right wheel encoder A/B
 *   A4     battery through a 1:2 divider       D13          status LED (on while a laser is on)
 * Build with -DFW_NO_VSYNC for a UVC webcam (no VSYNC wire): laser changes apply at once.
 */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <math.h>
#include <util/atomic.h>

#include "fw.h"
#include "hal.h"

#define BAUD_UBRR 16u             /* 115200 Bd with U2X at 16 MHz (2.1 % off, as every Arduino) */
#define SERVO_CENTRE_US 1500.0f   /* pulse at 0 rad */
#define SERVO_US_PER_RAD 636.62f  /* 1000 us over 90 degrees: set for your servo and linkage */
#define WHEEL_MAX_M_S 0.25f       /* track speed at full PWM */
#define BATTERY_V_PER_COUNT (5.0f * 2.0f / 1023.0f)
#define RESET_MAGIC 0x7253u

static fw_t fw;
static volatile uint32_t millis_count;
static volatile int32_t joint_counts, wheel_counts[2];
static volatile uint8_t vsync_flags;
static uint8_t boot_reason;
static uint32_t boot_random;
static uint16_t reset_magic __attribute__((section(".noinit")));
static float servo_target_rad, servo_trim_us;
static uint8_t rx_ring[128], tx_ring[128];
static volatile uint8_t rx_head, rx_tail, tx_head, tx_tail;
static uint8_t mcusr_at_boot __attribute__((section(".noinit")));

/* read (and clear) why the chip restarted before anything else runs; stop the watchdog */
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

/* ------------------------------------------------------------------ interrupts */

ISR(TIMER0_COMPA_vect) { millis_count++; }

static const int8_t quad[16] = {0, -1, 1, 0, 1, 0, 0, -1, -1, 0, 0, 1, 0, 1, -1, 0};
static uint8_t quad_c, quad_d;

ISR(PCINT1_vect) /* port C: joint A0/A1, left wheel A2/A3 */
{
    uint8_t now = PINC;
    joint_counts += quad[((quad_c & 0x03) << 2) | (now & 0x03)];
    wheel_counts[0] += quad[(quad_c & 0x0C) | ((now >> 2) & 0x03)];
    quad_c = now;
}

ISR(PCINT2_vect) /* port D: right wheel D6/D7 */
{
    uint8_t now = (uint8_t)(PIND >> 6);
    wheel_counts[1] += quad[((quad_d & 0x03) << 2) | (now & 0x03)];
    quad_d = now;
}

#ifndef FW_NO_VSYNC
ISR(INT0_vect) { fw_frame_boundary(&fw, 0); } /* rising VSYNC: the next frame starts */

static uint8_t vsync_rear_last;
ISR(PCINT0_vect)
{
    uint8_t level = (uint8_t)(PINB & _BV(PB2));
    if (level && !vsync_rear_last)
        fw_frame_boundary(&fw, 1);
    vsync_rear_last = level;
}
#endif

ISR(USART_RX_vect)
{
    uint8_t b = UDR0, next = (uint8_t)((rx_head + 1) & 127);
    if (next != rx_tail) { /* else: overrun, the byte is lost and the CRC catches it */
        rx_ring[rx_head] = b;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect)
{
    if (tx_tail == tx_head) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_ring[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1) & 127);
}

/* ------------------------------------------------------------------ hal.h */

uint32_t hal_millis(void)
{
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = millis_count; }
    return t;
}

void hal_serial_write(const uint8_t *data, uint16_t n)
{
    while (n--) {
        uint8_t next = (uint8_t)((tx_head + 1) & 127);
        while (next == tx_tail)
            wdt_reset(); /* the ring drains at 11.5 bytes per ms */
        tx_ring[tx_head] = *data++;
        tx_head = next;
        UCSR0B |= _BV(UDRIE0);
    }
}

void hal_laser_write(uint8_t scanner, uint8_t on, uint16_t power_uw)
{
    (void)power_uw; /* the reference module has a fixed power (its driver sets it); see docs/hardware.md */
    uint8_t pin = scanner ? _BV(PD5) : _BV(PD4);
    if (on)
        PORTD |= pin;
    else
        PORTD &= (uint8_t)~pin;
    if (PORTD & (_BV(PD4) | _BV(PD5)))
        PORTB |= _BV(PB5);
    else
        PORTB &= (uint8_t)~_BV(PB5);
}

static void servo_pulse(void)
{
    float us = SERVO_CENTRE_US + servo_target_rad * SERVO_US_PER_RAD + servo_trim_us;
    if (us < 900.0f)
        us = 900.0f;
    if (us > 2100.0f)
        us = 2100.0f;
    OCR1A = (uint16_t)(us * 2.0f); /* timer 1 counts at 2 MHz */
}

void hal_joint_servo_write(float target_rad)
{
    servo_target_rad = target_rad;
    servo_pulse();
}

int32_t hal_joint_encoder_counts(void)
{
    int32_t c;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { c = joint_counts; }
    return c;
}

static uint8_t duty(float v)
{
    float d = fabsf(v) / WHEEL_MAX_M_S * 255.0f;
    return (uint8_t)(d > 255.0f ? 255.0f : d);
}

void hal_motors_write(float left_m_s, float right_m_s)
{
    if (left_m_s < 0)
        PORTB |= _BV(PB4);
    else
        PORTB &= (uint8_t)~_BV(PB4);
    if (right_m_s < 0)
        PORTB |= _BV(PB0);
    else
        PORTB &= (uint8_t)~_BV(PB0);
    OCR2A = duty(left_m_s);
    OCR2B = duty(right_m_s);
}

void hal_wheel_encoder_counts(int32_t *left, int32_t *right)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        *left = wheel_counts[0];
        *right = wheel_counts[1];
    }
}

static uint16_t adc_read(uint8_t admux)
{
    ADMUX = admux;
    ADCSRA |= _BV(ADSC);
    while (ADCSRA & _BV(ADSC))
        ;
    ADCSRA |= _BV(ADSC); /* the first conversion after a switch of reference is discarded */
    while (ADCSRA & _BV(ADSC))
        ;
    return ADC;
}

float hal_battery_v(void) { return (float)adc_read(_BV(REFS0) | 4) * BATTERY_V_PER_COUNT; }

/* the chip's own sensor, 1.1 V reference: about 1 count per degC, 324 counts at 25 degC */
float hal_temperature_c(void) { return (float)adc_read(_BV(REFS1) | _BV(REFS0) | 8) - 324.31f + 25.0f; }

void hal_watchdog_kick(void) { wdt_reset(); }
uint8_t hal_boot_reason(void) { return boot_reason; }

uint32_t hal_random32(void)
{
    uint32_t x = boot_random;
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    return boot_random = x ? x : 0x9E3779B9u;
}

void hal_restart(void)
{
    while (tx_tail != tx_head) /* the ACK leaves first */
        ;
    while (!(UCSR0A & _BV(UDRE0)))
        ;
    reset_magic = RESET_MAGIC;
    wdt_enable(WDTO_15MS);
    for (;;)
        ;
}

/* ------------------------------------------------------------------ start */

static void board_init(void)
{
    uint8_t why = mcusr_at_boot;
    boot_reason = BOOT_POWER_ON;
    if ((why & _BV(WDRF)) && reset_magic == RESET_MAGIC)
        boot_reason = BOOT_COMMAND;
    else if (why & _BV(WDRF))
        boot_reason = BOOT_WATCHDOG;
    else if (why & _BV(BORF))
        boot_reason = BOOT_BROWN_OUT;
    reset_magic = 0;

    DDRD |= _BV(PD1) | _BV(PD3) | _BV(PD4) | _BV(PD5);
    DDRB |= _BV(PB0) | _BV(PB1) | _BV(PB3) | _BV(PB4) | _BV(PB5);
    PORTC |= 0x0F;                   /* encoder pull-ups */
    PORTD |= _BV(PD6) | _BV(PD7);

    TCCR0A = _BV(WGM01);             /* timer 0: 1 kHz tick */
    TCCR0B = _BV(CS01) | _BV(CS00);
    OCR0A = 249;
    TIMSK0 = _BV(OCIE0A);
    TCCR1A = _BV(COM1A1) | _BV(WGM11); /* timer 1: servo, fast PWM, TOP = ICR1, 2 MHz */
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);
    ICR1 = 39999;                    /* 20 ms */
    TCCR2A = _BV(COM2A1) | _BV(COM2B1) | _BV(WGM21) | _BV(WGM20); /* timer 2: motors, 7.8 kHz */
    TCCR2B = _BV(CS21);

    PCMSK1 = 0x0F;                   /* PC0..PC3 */
    PCMSK2 = _BV(PCINT22) | _BV(PCINT23);
    PCICR = _BV(PCIE1) | _BV(PCIE2);
#ifndef FW_NO_VSYNC
    EICRA = _BV(ISC01) | _BV(ISC00); /* INT0 on the rising edge */
    EIMSK = _BV(INT0);
    PCMSK0 = _BV(PCINT2);
    PCICR |= _BV(PCIE0);
#endif
    ADCSRA = _BV(ADEN) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0); /* 125 kHz ADC clock */

    UCSR0A = _BV(U2X0);
    UBRR0 = BAUD_UBRR;
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);

    /* boot_id: a boot counter in EEPROM (never the same twice in a row) mixed with ADC noise */
    uint32_t counter = eeprom_read_dword((uint32_t *)0) + 1u;
    eeprom_update_dword((uint32_t *)0, counter);
    uint32_t noise = 0;
    for (uint8_t i = 0; i < 32; i++)
        noise = (noise << 1 | (noise >> 31)) ^ adc_read(_BV(REFS1) | _BV(REFS0) | 8);
    boot_random = counter * 2654435761u ^ noise;
    quad_c = PINC;
    quad_d = (uint8_t)(PIND >> 6);
}

int main(void)
{
    fw_config_t cfg;
    fw_default_config(&cfg);
    board_init();
    wdt_enable(WDTO_250MS);
    sei();
    fw_init(&fw, &cfg);
    uint32_t last_poll = 0, last_servo = 0;
    for (;;) {
        while (rx_tail != rx_head) {
            uint8_t b = rx_ring[rx_tail];
            rx_tail = (uint8_t)((rx_tail + 1) & 127);
            fw_receive(&fw, &b, 1);
        }
#ifdef FW_NO_VSYNC
        fw_frame_boundary(&fw, 0); /* no VSYNC: at once; the agent drops the frame in flight */
        fw_frame_boundary(&fw, 1);
#endif
        uint32_t now = hal_millis();
        if (now - last_poll >= 5u) {
            fw_poll(&fw);
            last_poll = now;
        }
        if (now - last_servo >= 20u) { /* close the loop on the encoder, once per servo period */
            float err_rad = servo_target_rad - (float)hal_joint_encoder_counts() * FW_JOINT_COUNT_RAD;
            servo_trim_us += 0.2f * err_rad * SERVO_US_PER_RAD;
            if (servo_trim_us > 150.0f)
                servo_trim_us = 150.0f;
            if (servo_trim_us < -150.0f)
                servo_trim_us = -150.0f;
            servo_pulse();
            last_servo = now;
        }
    }
}
