/*
 * triscan MCU protocol, version 1 (docs/mcu-protocol.md): CRC-16/CCITT-FALSE, COBS framing,
 * frame header, an incremental receiver and the payload encoders. Pure C99, no I/O, no heap.
 *
 * A frame on the wire: 0x00 | COBS(version u8, type u8, seq u16, length u16, payload, crc u16) | 0x00,
 * every multi-byte field little-endian, floats IEEE-754 binary32.
 */
#ifndef TRISCAN_PROTO_H
#define TRISCAN_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define PROTO_VERSION 1u
#define PROTO_HEADER_SIZE 6u
#define PROTO_CRC_SIZE 2u
#define PROTO_MAX_PAYLOAD 255u
/* header + payload + CRC: 263 bytes */
#define PROTO_MAX_FRAME (PROTO_HEADER_SIZE + PROTO_MAX_PAYLOAD + PROTO_CRC_SIZE)
/* COBS adds one byte per 254: 265 bytes without delimiters */
#define PROTO_MAX_ENCODED (PROTO_MAX_FRAME + (PROTO_MAX_FRAME + 253u) / 254u)
/* encoded size of a frame with n payload bytes, delimiters included */
#define PROTO_WIRE_SIZE(n) (2u + (PROTO_HEADER_SIZE + (n) + PROTO_CRC_SIZE) + \
                            (PROTO_HEADER_SIZE + (n) + PROTO_CRC_SIZE + 253u) / 254u)
#define PROTO_POWER_UNCHANGED 0xFFFFu

enum msg_type {
    MSG_SET_LASER = 0x10,
    MSG_SET_JOINT = 0x20,
    MSG_READ_JOINT = 0x21,
    MSG_DRIVE = 0x30,
    MSG_STOP = 0x31,
    MSG_READ_ODOMETRY = 0x32,
    MSG_READ_STATUS = 0x40,
    MSG_RESET = 0x50,
    MSG_ACK = 0x80,
    MSG_NACK = 0x81,
    MSG_BOOT = 0x82
};

enum nack_code {
    NACK_UNKNOWN_TYPE = 1,
    NACK_BAD_LENGTH = 2,
    NACK_BAD_VALUE = 3,
    NACK_BAD_VERSION = 4,
    NACK_BUSY = 5,
    NACK_HARDWARE_FAULT = 6
};

enum fault_bits {
    FAULT_LOW_BATTERY = 1ul << 0,
    FAULT_OVER_TEMPERATURE = 1ul << 1,
    FAULT_JOINT_STALL = 1ul << 2,
    FAULT_LASER_FAULT = 1ul << 3,
    FAULT_MOTOR_FAULT = 1ul << 4,
    FAULT_WATCHDOG_RESET = 1ul << 5,
    FAULT_BUMP = 1ul << 6, /* the body touched something; tracks stopped (reported by bumper switches) */
    FAULT_FALL = 1ul << 7  /* the robot fell (a cliff sensor, or the IMU) */
};

enum boot_reason { BOOT_POWER_ON = 0, BOOT_COMMAND = 1, BOOT_WATCHDOG = 2, BOOT_BROWN_OUT = 3 };

/* why the receiver dropped a chunk (the Python codec's FrameError kinds) */
enum frame_error { FRAME_OK = 0, FRAME_COBS, FRAME_SHORT, FRAME_LENGTH, FRAME_CRC, FRAME_VERSION };

/* A decoded, checked frame; payload points into the receiver's buffer until the next byte. */
typedef struct {
    uint8_t version;
    uint8_t type;
    uint16_t seq;
    uint16_t length;
    const uint8_t *payload;
} proto_frame_t;

/* what a receiver has seen and skipped; the same counters as the Python PacketizerStats */
typedef struct {
    uint32_t frames, garbage, truncated, crc_errors, length_errors, version_errors, overflows, bytes_skipped;
} proto_stats_t;

/* Incremental receiver: feed bytes, get complete valid frames. */
typedef struct {
    uint8_t buf[PROTO_MAX_ENCODED];
    uint8_t frame[PROTO_MAX_ENCODED];
    uint16_t len;
    uint8_t overflowing;
    proto_stats_t stats;
} proto_rx_t;

uint16_t crc16_ccitt_false(const uint8_t *p, size_t n, uint16_t crc);

/* COBS-encode n bytes into out (room for n + n/254 + 1 bytes); returns the encoded length. */
size_t cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* COBS-decode n bytes into out (room for n bytes); returns the length, or -1 if not valid COBS. */
int cobs_decode(const uint8_t *in, size_t n, uint8_t *out);

/* Check a decoded frame (header, length, CRC, version); fills *f on FRAME_OK. */
enum frame_error proto_unpack(const uint8_t *raw, size_t n, proto_frame_t *f);

/* Wire bytes (delimiters included) of one frame into out (room for PROTO_WIRE_SIZE(n)). */
size_t proto_encode(uint8_t type, uint16_t seq, const uint8_t *payload, uint16_t n, uint8_t *out);

void proto_rx_init(proto_rx_t *rx);
/* Feed one byte; returns 1 and fills *f when it completes a valid frame, else 0. */
int proto_rx_byte(proto_rx_t *rx, uint8_t byte, proto_frame_t *f);
/* Forget a partial frame (counters kept). */
void proto_rx_reset(proto_rx_t *rx);

/* little-endian field access */
void put_u16(uint8_t *p, uint16_t v);
void put_u32(uint8_t *p, uint32_t v);
void put_f32(uint8_t *p, float v);
uint16_t get_u16(const uint8_t *p);
uint32_t get_u32(const uint8_t *p);
float get_f32(const uint8_t *p);

/* ACK bodies (the bytes after the command-type byte) */
#define BODY_LASER_SIZE 4u
#define BODY_JOINT_SIZE 9u
#define BODY_ODOMETRY_SIZE 40u
#define BODY_STATUS_SIZE 16u
#define BOOT_PAYLOAD_SIZE 7u

typedef struct { uint8_t scanner, on; uint16_t power_uw; } laser_state_t;
typedef struct { float angle_rad, target_rad; uint8_t flags; } joint_state_t;
/* cov: upper triangle xx, xy, xyaw, yy, yyaw, yawyaw (m², m·rad, rad²) */
typedef struct { uint32_t stamp_ms; float x_m, y_m, yaw_rad, cov[6]; } odometry_pose_t;
typedef struct { float battery_v, temperature_c; uint32_t faults, uptime_ms; } mcu_status_t;
typedef struct { uint16_t firmware_version; uint32_t boot_id; uint8_t reason; } boot_notice_t;

void pack_laser_state(const laser_state_t *s, uint8_t *p);
void pack_joint_state(const joint_state_t *s, uint8_t *p);
void pack_odometry(const odometry_pose_t *s, uint8_t *p);
void pack_status(const mcu_status_t *s, uint8_t *p);
void pack_boot(const boot_notice_t *s, uint8_t *p);
void unpack_laser_state(const uint8_t *p, laser_state_t *s);
void unpack_joint_state(const uint8_t *p, joint_state_t *s);
void unpack_odometry(const uint8_t *p, odometry_pose_t *s);
void unpack_status(const uint8_t *p, mcu_status_t *s);
void unpack_boot(const uint8_t *p, boot_notice_t *s);

#endif
