/*
 * The firmware core: everything docs/mcu-protocol.md asks of the MCU, on top of hal.h.
 * Pure logic: the board feeds it bytes, frame boundaries and polls; it drives the hardware
 * through hal.h and answers through hal_serial_write().
 */
#ifndef TRISCAN_FW_H
#define TRISCAN_FW_H

#include <stdint.h>

#include "proto.h"

#define FW_VERSION 1u
/* the joint encoder's resolution: 0.1 degree per count, rad */
#define FW_JOINT_COUNT_RAD 0.0017453292f

/* What a board (or a host run) sets; fw_default_config() gives the SCANNER.md figures. */
typedef struct {
    float joint_min_rad, joint_max_rad; /* travel limits; targets beyond are NACKed BAD_VALUE */
    uint16_t joint_settle_ms;           /* still "moving" this long after reaching the target */
    uint16_t laser_default_uw;          /* power at boot, uW */
    uint16_t laser_max_uw;              /* largest accepted power, uW */
    float max_v_m_s, max_omega_rad_s;   /* largest accepted DRIVE command */
    float wheel_base_m;                 /* distance between the track centres, m */
    float wheel_m_per_count;            /* track travel per wheel encoder count, m */
    float wheel_sigma_per_sqrt_m;       /* odometry noise: 1-sigma of a track's travel per sqrt(m) */
    float origin_x_m, origin_y_m, origin_yaw_rad;   /* odometry pose at boot */
    float origin_sigma[3];              /* its 1-sigma (x m, y m, yaw rad) */
    float low_battery_v;                /* LOW_BATTERY below this, V */
    float over_temperature_c;           /* OVER_TEMPERATURE above this, degC */
} fw_config_t;

typedef struct {
    uint32_t commands, executed, duplicates, nacks;
} fw_counters_t;

typedef struct {
    fw_config_t cfg;
    proto_rx_t rx;
    fw_counters_t counters;
    uint32_t boot_id;
    uint8_t boot_reason;
    /* lasers: what is commanded (applied at the next frame boundary) and what is out */
    /* volatile: fw_frame_boundary() may run in an interrupt (VSYNC) between two commands */
    volatile laser_state_t laser_cmd[2];
    laser_state_t laser_out[2];
    volatile uint8_t laser_pending[2];
    /* joint */
    float joint_target_rad;
    uint32_t joint_on_target_ms; /* since when the encoder reads the target */
    uint8_t joint_on_target;
    /* odometry */
    float x_m, y_m, yaw_rad, cov[6];
    int32_t wheel_last[2];
    /* duplicate cache: the last executed command and its reply */
    uint8_t last_valid, last_type, last_len;
    uint16_t last_seq;
    uint8_t last_payload[16];
    uint8_t reply[PROTO_WIRE_SIZE(1u + BODY_ODOMETRY_SIZE)];
    uint8_t reply_len;
    uint8_t restart_requested;
} fw_t;

void fw_default_config(fw_config_t *cfg);
/* (Re)start: outputs safe (lasers off, joint held, tracks stopped), odometry at its origin,
 * duplicate cache forgotten, then one BOOT notice with a fresh boot_id. */
void fw_init(fw_t *fw, const fw_config_t *cfg);
/* bytes from the serial line */
void fw_receive(fw_t *fw, const uint8_t *data, uint16_t n);
/* a camera frame boundary (VSYNC) of scanner 0 (front) or 1 (rear): pending laser changes apply */
void fw_frame_boundary(fw_t *fw, uint8_t scanner);
/* housekeeping: joint settling, odometry integration, watchdog; call at least every 10 ms */
void fw_poll(fw_t *fw);
/* handle one decoded frame (what fw_receive does per frame) */
void fw_handle(fw_t *fw, const proto_frame_t *f);

#endif
