/*
 * The hardware layer: the one interface between the firmware core (fw.c) and a board.
 * Two implementations: hal_host.c (simulated hardware on a Linux host, for tests and the
 * simulator) and hal_avr.c (ATmega328P, Arduino Uno/Nano class).
 *
 * Units: s, m, rad, V, degC; angles are positive when they raise the beam; wheel speeds are
 * forward positive. The board calls back into the core with fw_receive() (serial bytes),
 * fw_frame_boundary() (a camera's VSYNC) and fw_poll() (often, at least every 10 ms).
 */
#ifndef TRISCAN_HAL_H
#define TRISCAN_HAL_H

#include <stdint.h>

/* timer: milliseconds since this boot (wraps after 49 days) */
uint32_t hal_millis(void);

/* serial line to the host: queue n bytes for sending */
void hal_serial_write(const uint8_t *data, uint16_t n);

/* laser GPIO of scanner 0 (front) or 1 (rear); power_uw as the driver can apply it */
void hal_laser_write(uint8_t scanner, uint8_t on, uint16_t power_uw);

/* joint: servo PWM towards target_rad; encoder position in counts (FW_JOINT_COUNT_RAD each) */
void hal_joint_servo_write(float target_rad);
int32_t hal_joint_encoder_counts(void);

/* tracks: motor PWM for a wheel speed (m/s, left and right); wheel encoder counts */
void hal_motors_write(float left_m_s, float right_m_s);
void hal_wheel_encoder_counts(int32_t *left, int32_t *right);

/* board: supply and temperature, watchdog, why it started, a random number, restart */
float hal_battery_v(void);
float hal_temperature_c(void);
void hal_watchdog_kick(void);
uint8_t hal_boot_reason(void);
uint32_t hal_random32(void);
/* restart the MCU after the current reply has left (RESET command); reason BOOT_COMMAND */
void hal_restart(void);

#endif
