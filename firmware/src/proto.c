/* triscan MCU protocol codec (see proto.h and docs/mcu-protocol.md). */
#include "proto.h"

#include <string.h>

uint16_t crc16_ccitt_false(const uint8_t *p, size_t n, uint16_t crc)
{
    while (n--) {
        crc ^= (uint16_t)((uint16_t)(*p++) << 8);
        for (int i = 0; i < 8; i++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int cobs_decode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t i = 0, o = 0;
    if (n == 0)
        return -1;
    while (i < n) {
        uint8_t code = in[i];
        if (code == 0 || i + code > n)
            return -1;
        for (size_t k = i + 1; k < i + code; k++) {
            if (in[k] == 0)
                return -1;
            out[o++] = in[k];
        }
        i += code;
        if (code != 0xFF && i < n)
            out[o++] = 0;
    }
    return (int)o;
}

void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }

void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}

void put_f32(uint8_t *p, float v)
{
    uint32_t u;
    memcpy(&u, &v, 4);
    put_u32(p, u);
}

uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

float get_f32(const uint8_t *p)
{
    uint32_t u = get_u32(p);
    float v;
    memcpy(&v, &u, 4);
    return v;
}

enum frame_error proto_unpack(const uint8_t *raw, size_t n, proto_frame_t *f)
{
    if (n < PROTO_HEADER_SIZE + PROTO_CRC_SIZE)
        return FRAME_SHORT;
    uint16_t length = get_u16(raw + 4);
    if (length > PROTO_MAX_PAYLOAD)
        return FRAME_LENGTH;
    size_t expected = PROTO_HEADER_SIZE + (size_t)length + PROTO_CRC_SIZE;
    if (n != expected)
        return n < expected ? FRAME_SHORT : FRAME_LENGTH;
    if (get_u16(raw + expected - PROTO_CRC_SIZE) != crc16_ccitt_false(raw, expected - PROTO_CRC_SIZE, 0xFFFFu))
        return FRAME_CRC;
    if (raw[0] != PROTO_VERSION)
        return FRAME_VERSION;
    f->version = raw[0];
    f->type = raw[1];
    f->seq = get_u16(raw + 2);
    f->length = length;
    f->payload = raw + PROTO_HEADER_SIZE;
    return FRAME_OK;
}

size_t proto_encode(uint8_t type, uint16_t seq, const uint8_t *payload, uint16_t n, uint8_t *out)
{
    uint8_t raw[PROTO_MAX_FRAME];
    if (n > PROTO_MAX_PAYLOAD)
        n = PROTO_MAX_PAYLOAD;
    raw[0] = PROTO_VERSION;
    raw[1] = type;
    put_u16(raw + 2, seq);
    put_u16(raw + 4, n);
    if (n)
        memcpy(raw + PROTO_HEADER_SIZE, payload, n);
    put_u16(raw + PROTO_HEADER_SIZE + n, crc16_ccitt_false(raw, PROTO_HEADER_SIZE + n, 0xFFFFu));
    out[0] = 0;
    size_t m = cobs_encode(raw, PROTO_HEADER_SIZE + n + PROTO_CRC_SIZE, out + 1);
    out[1 + m] = 0;
    return m + 2;
}

void proto_rx_init(proto_rx_t *rx) { memset(rx, 0, sizeof *rx); }

void proto_rx_reset(proto_rx_t *rx)
{
    rx->stats.bytes_skipped += rx->len;
    rx->len = 0;
    rx->overflowing = 0;
}

int proto_rx_byte(proto_rx_t *rx, uint8_t byte, proto_frame_t *f)
{
    proto_stats_t *s = &rx->stats;
    if (byte != 0) {
        if (rx->overflowing) { /* counted when the run ends (or every 266 bytes), as pending bytes */
            if (++rx->len > PROTO_MAX_ENCODED) {
                s->bytes_skipped += rx->len;
                rx->len = 0;
            }
        } else if (rx->len == PROTO_MAX_ENCODED) { /* more than 265 bytes without a delimiter */
            s->overflows++;
            s->bytes_skipped += (uint32_t)rx->len + 1u;
            rx->len = 0;
            rx->overflowing = 1;
        } else {
            rx->buf[rx->len++] = byte;
        }
        return 0;
    }
    uint16_t len = rx->len;
    rx->len = 0;
    if (rx->overflowing) {
        rx->overflowing = 0;
        s->bytes_skipped += len;
        return 0;
    }
    if (len == 0) /* the gap between two frames */
        return 0;
    int n = cobs_decode(rx->buf, len, rx->frame);
    enum frame_error err = n < 0 ? FRAME_COBS : proto_unpack(rx->frame, (size_t)n, f);
    switch (err) {
    case FRAME_OK: s->frames++; return 1;
    case FRAME_COBS: s->garbage++; break;
    case FRAME_SHORT: s->truncated++; break;
    case FRAME_LENGTH: s->length_errors++; break;
    case FRAME_CRC: s->crc_errors++; break;
    case FRAME_VERSION: s->version_errors++; break;
    }
    s->bytes_skipped += len;
    return 0;
}

void pack_laser_state(const laser_state_t *s, uint8_t *p)
{
    p[0] = s->scanner;
    p[1] = s->on;
    put_u16(p + 2, s->power_uw);
}

void pack_joint_state(const joint_state_t *s, uint8_t *p)
{
    put_f32(p, s->angle_rad);
    put_f32(p + 4, s->target_rad);
    p[8] = s->flags;
}

void pack_odometry(const odometry_pose_t *s, uint8_t *p)
{
    put_u32(p, s->stamp_ms);
    put_f32(p + 4, s->x_m);
    put_f32(p + 8, s->y_m);
    put_f32(p + 12, s->yaw_rad);
    for (int i = 0; i < 6; i++)
        put_f32(p + 16 + 4 * i, s->cov[i]);
}

void pack_status(const mcu_status_t *s, uint8_t *p)
{
    put_f32(p, s->battery_v);
    put_f32(p + 4, s->temperature_c);
    put_u32(p + 8, s->faults);
    put_u32(p + 12, s->uptime_ms);
}

void pack_boot(const boot_notice_t *s, uint8_t *p)
{
    put_u16(p, s->firmware_version);
    put_u32(p + 2, s->boot_id);
    p[6] = s->reason;
}

void unpack_laser_state(const uint8_t *p, laser_state_t *s)
{
    s->scanner = p[0];
    s->on = p[1];
    s->power_uw = get_u16(p + 2);
}

void unpack_joint_state(const uint8_t *p, joint_state_t *s)
{
    s->angle_rad = get_f32(p);
    s->target_rad = get_f32(p + 4);
    s->flags = p[8];
}

void unpack_odometry(const uint8_t *p, odometry_pose_t *s)
{
    s->stamp_ms = get_u32(p);
    s->x_m = get_f32(p + 4);
    s->y_m = get_f32(p + 8);
    s->yaw_rad = get_f32(p + 12);
    for (int i = 0; i < 6; i++)
        s->cov[i] = get_f32(p + 16 + 4 * i);
}

void unpack_status(const uint8_t *p, mcu_status_t *s)
{
    s->battery_v = get_f32(p);
    s->temperature_c = get_f32(p + 4);
    s->faults = get_u32(p + 8);
    s->uptime_ms = get_u32(p + 12);
}

void unpack_boot(const uint8_t *p, boot_notice_t *s)
{
    s->firmware_version = get_u16(p);
    s->boot_id = get_u32(p + 2);
    s->reason = p[6];
}
