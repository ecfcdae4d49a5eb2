/* The firmware core (see fw.h): commands, replies, duplicates, lasers, joint, odometry, boot. */
#include "fw.h"

#include <math.h>
#include <string.h>

#include "hal.h"

void fw_default_config(fw_config_t *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    cfg->joint_min_rad = -0.52359878f; /* -30 degrees */
    cfg->joint_max_rad = 0.52359878f;
    cfg->joint_settle_ms = 20;
    cfg->laser_default_uw = 1000; /* 1 mW, the class 2 module docs/optics.md assumes */
    cfg->laser_max_uw = 5000;
    cfg->max_v_m_s = 0.2f;
    cfg->max_omega_rad_s = 2.0f;
    cfg->wheel_base_m = 0.08f;
    cfg->wheel_m_per_count = 0.0001f;
    cfg->wheel_sigma_per_sqrt_m = 0.01f;
    cfg->low_battery_v = 6.8f;
    cfg->over_temperature_c = 70.0f;
}

static void send(fw_t *fw, uint8_t type, uint16_t seq, const uint8_t *payload, uint16_t n)
{
    fw->reply_len = (uint8_t)proto_encode(type, seq, payload, n, fw->reply);
    hal_serial_write(fw->reply, fw->reply_len);
}

static void nack(fw_t *fw, const proto_frame_t *f, uint8_t code)
{
    uint8_t p[2] = {f->type, code};
    fw->counters.nacks++;
    send(fw, MSG_NACK, f->seq, p, 2);
}

static void ack(fw_t *fw, const proto_frame_t *f, const uint8_t *body, uint16_t n)
{
    uint8_t p[1 + BODY_ODOMETRY_SIZE];
    p[0] = f->type;
    if (n)
        memcpy(p + 1, body, n);
    fw->counters.executed++;
    send(fw, MSG_ACK, f->seq, p, (uint16_t)(n + 1));
}

/* ------------------------------------------------------------------ joint */

static void joint_update(fw_t *fw, int32_t counts)
{
    float angle = (float)counts * FW_JOINT_COUNT_RAD;
    int on = fabsf(angle - fw->joint_target_rad) <= 0.505f * FW_JOINT_COUNT_RAD;
    if (on && !fw->joint_on_target) {
        fw->joint_on_target = 1;
        fw->joint_on_target_ms = hal_millis();
    } else if (!on) {
        fw->joint_on_target = 0;
    }
}

static void joint_state(fw_t *fw, uint8_t *body)
{
    int32_t counts = hal_joint_encoder_counts();
    joint_update(fw, counts);
    joint_state_t s;
    s.angle_rad = (float)counts * FW_JOINT_COUNT_RAD;
    s.target_rad = fw->joint_target_rad;
    s.flags = (uint8_t)(!fw->joint_on_target ||
                        (uint32_t)(hal_millis() - fw->joint_on_target_ms) < fw->cfg.joint_settle_ms);
    pack_joint_state(&s, body);
}

/* ------------------------------------------------------------------ odometry */

static void odometry_update(fw_t *fw)
{
    int32_t l, r;
    hal_wheel_encoder_counts(&l, &r);
    int32_t cl = l - fw->wheel_last[0], cr = r - fw->wheel_last[1];
    if (cl == 0 && cr == 0)
        return;
    fw->wheel_last[0] = l;
    fw->wheel_last[1] = r;
    const fw_config_t *c = &fw->cfg;
    float dl = (float)cl * c->wheel_m_per_count, dr = (float)cr * c->wheel_m_per_count;
    float ds = 0.5f * (dl + dr), dth = (dr - dl) / c->wheel_base_m;
    float mid = fw->yaw_rad + 0.5f * dth, co = cosf(mid), si = sinf(mid);
    fw->x_m += ds * co;
    fw->y_m += ds * si;
    fw->yaw_rad += dth;
    /* covariance: P = Fx P Fx' + Fu Q Fu', Q = diag(k^2 |dl|, k^2 |dr|) */
    float *u = fw->cov;
    float P[3][3] = {{u[0], u[1], u[2]}, {u[1], u[3], u[4]}, {u[2], u[4], u[5]}};
    float Fx[3][3] = {{1.0f, 0.0f, -ds * si}, {0.0f, 1.0f, ds * co}, {0.0f, 0.0f, 1.0f}};
    float b2 = 0.5f / c->wheel_base_m;
    float Fu[3][2] = {{0.5f * co + ds * si * b2, 0.5f * co - ds * si * b2},
                      {0.5f * si - ds * co * b2, 0.5f * si + ds * co * b2},
                      {-1.0f / c->wheel_base_m, 1.0f / c->wheel_base_m}};
    float k2 = c->wheel_sigma_per_sqrt_m * c->wheel_sigma_per_sqrt_m;
    float q[2] = {k2 * fabsf(dl), k2 * fabsf(dr)};
    float T[3][3], N[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            T[i][j] = 0.0f;
            for (int k = 0; k < 3; k++)
                T[i][j] += Fx[i][k] * P[k][j];
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            N[i][j] = Fu[i][0] * q[0] * Fu[j][0] + Fu[i][1] * q[1] * Fu[j][1];
            for (int k = 0; k < 3; k++)
                N[i][j] += T[i][k] * Fx[j][k];
        }
    u[0] = N[0][0]; u[1] = N[0][1]; u[2] = N[0][2]; u[3] = N[1][1]; u[4] = N[1][2]; u[5] = N[2][2];
}

static void tracks(fw_t *fw, float v, float omega)
{
    odometry_update(fw); /* what was driven so far counts with the old command */
    float half = 0.5f * omega * fw->cfg.wheel_base_m;
    hal_motors_write(v - half, v + half);
}

/* ------------------------------------------------------------------ commands */

static void execute(fw_t *fw, const proto_frame_t *f)
{
    static const struct { uint8_t type, length; } known[] = {
        {MSG_SET_LASER, 4}, {MSG_SET_JOINT, 4}, {MSG_READ_JOINT, 0}, {MSG_DRIVE, 8},
        {MSG_STOP, 0}, {MSG_READ_ODOMETRY, 0}, {MSG_READ_STATUS, 0}, {MSG_RESET, 0}};
    uint8_t body[BODY_ODOMETRY_SIZE];
    unsigned i;
    for (i = 0; i < sizeof known / sizeof known[0]; i++)
        if (known[i].type == f->type)
            break;
    if (i == sizeof known / sizeof known[0]) {
        nack(fw, f, NACK_UNKNOWN_TYPE);
        return;
    }
    if (f->length != known[i].length) {
        nack(fw, f, NACK_BAD_LENGTH);
        return;
    }
    const uint8_t *p = f->payload;
    const fw_config_t *c = &fw->cfg;
    switch (f->type) {
    case MSG_SET_LASER: {
        uint8_t s = p[0], on = p[1];
        uint16_t power = get_u16(p + 2);
        if (s > 1 || on > 1) {
            nack(fw, f, NACK_BAD_VALUE);
            return;
        }
        if (power == PROTO_POWER_UNCHANGED)
            power = fw->laser_cmd[s].power_uw;
        if (power > c->laser_max_uw) {
            nack(fw, f, NACK_BAD_VALUE);
            return;
        }
        laser_state_t next = {s, on, power};
        fw->laser_cmd[s].on = on; /* then pending: the boundary never sees half a command */
        fw->laser_cmd[s].power_uw = power;
        fw->laser_pending[s] = 1; /* applied at the next frame boundary */
        pack_laser_state(&next, body);
        ack(fw, f, body, BODY_LASER_SIZE);
        return;
    }
    case MSG_SET_JOINT: {
        float a = get_f32(p);
        if (!isfinite(a) || a < c->joint_min_rad - 1e-6f || a > c->joint_max_rad + 1e-6f) {
            nack(fw, f, NACK_BAD_VALUE);
            return;
        }
        a = a < c->joint_min_rad ? c->joint_min_rad : (a > c->joint_max_rad ? c->joint_max_rad : a);
        fw->joint_target_rad = a;
        fw->joint_on_target = 0; /* the settling time starts again */
        hal_joint_servo_write(a);
        joint_state(fw, body);
        ack(fw, f, body, BODY_JOINT_SIZE);
        return;
    }
    case MSG_READ_JOINT:
        joint_state(fw, body);
        ack(fw, f, body, BODY_JOINT_SIZE);
        return;
    case MSG_DRIVE: {
        float v = get_f32(p), w = get_f32(p + 4);
        if (!isfinite(v) || !isfinite(w) || fabsf(v) > c->max_v_m_s || fabsf(w) > c->max_omega_rad_s) {
            nack(fw, f, NACK_BAD_VALUE);
            return;
        }
        tracks(fw, v, w);
        ack(fw, f, body, 0);
        return;
    }
    case MSG_STOP:
        tracks(fw, 0.0f, 0.0f);
        ack(fw, f, body, 0);
        return;
    case MSG_READ_ODOMETRY: {
        odometry_update(fw);
        odometry_pose_t o;
        o.stamp_ms = hal_millis();
        o.x_m = fw->x_m;
        o.y_m = fw->y_m;
        o.yaw_rad = fw->yaw_rad;
        memcpy(o.cov, fw->cov, sizeof o.cov);
        pack_odometry(&o, body);
        ack(fw, f, body, BODY_ODOMETRY_SIZE);
        return;
    }
    case MSG_READ_STATUS: {
        mcu_status_t s;
        s.battery_v = hal_battery_v();
        s.temperature_c = hal_temperature_c();
        s.faults = 0;
        if (s.battery_v < c->low_battery_v)
            s.faults |= FAULT_LOW_BATTERY;
        if (s.temperature_c > c->over_temperature_c)
            s.faults |= FAULT_OVER_TEMPERATURE;
        if (fw->boot_reason == BOOT_WATCHDOG)
            s.faults |= FAULT_WATCHDOG_RESET;
        s.uptime_ms = hal_millis();
        pack_status(&s, body);
        ack(fw, f, body, BODY_STATUS_SIZE);
        return;
    }
    case MSG_RESET:
        ack(fw, f, body, 0);
        fw->restart_requested = 1;
        hal_restart();
        return;
    default:
        nack(fw, f, NACK_UNKNOWN_TYPE);
        return;
    }
}

void fw_handle(fw_t *fw, const proto_frame_t *f)
{
    fw->counters.commands++;
    if (fw->last_valid && f->seq == fw->last_seq && f->type == fw->last_type && f->length == fw->last_len &&
        memcmp(f->payload, fw->last_payload, f->length) == 0) {
        /* a retry after a lost reply: the cached reply again, the command not run twice */
        fw->counters.duplicates++;
        hal_serial_write(fw->reply, fw->reply_len);
        return;
    }
    execute(fw, f);
    /* the cache holds commands (at most 8 payload bytes); a longer frame is always refused,
     * and refusing it again changes nothing */
    fw->last_valid = f->length <= sizeof fw->last_payload && !fw->restart_requested;
    if (fw->last_valid) {
        fw->last_seq = f->seq;
        fw->last_type = f->type;
        fw->last_len = (uint8_t)f->length;
        memcpy(fw->last_payload, f->payload, f->length);
    }
}

void fw_receive(fw_t *fw, const uint8_t *data, uint16_t n)
{
    proto_frame_t f;
    for (uint16_t i = 0; i < n && !fw->restart_requested; i++)
        if (proto_rx_byte(&fw->rx, data[i], &f))
            fw_handle(fw, &f);
}

void fw_frame_boundary(fw_t *fw, uint8_t scanner)
{
    if (scanner > 1 || !fw->laser_pending[scanner])
        return;
    fw->laser_pending[scanner] = 0;
    fw->laser_out[scanner].scanner = scanner;
    fw->laser_out[scanner].on = fw->laser_cmd[scanner].on;
    fw->laser_out[scanner].power_uw = fw->laser_cmd[scanner].power_uw;
    hal_laser_write(scanner, fw->laser_out[scanner].on, fw->laser_out[scanner].power_uw);
}

void fw_poll(fw_t *fw)
{
    hal_watchdog_kick();
    joint_update(fw, hal_joint_encoder_counts());
    odometry_update(fw);
}

void fw_init(fw_t *fw, const fw_config_t *cfg)
{
    memset(fw, 0, sizeof *fw);
    fw->cfg = *cfg;
    proto_rx_init(&fw->rx);
    fw->boot_reason = hal_boot_reason();
    fw->boot_id = hal_random32();
    for (uint8_t s = 0; s < 2; s++) {
        laser_state_t off = {s, 0, cfg->laser_default_uw};
        fw->laser_out[s] = off;
        fw->laser_cmd[s].scanner = s;
        fw->laser_cmd[s].on = 0;
        fw->laser_cmd[s].power_uw = cfg->laser_default_uw;
        hal_laser_write(s, 0, cfg->laser_default_uw);
    }
    fw->joint_target_rad = (float)hal_joint_encoder_counts() * FW_JOINT_COUNT_RAD; /* hold it where it is */
    hal_joint_servo_write(fw->joint_target_rad);
    hal_motors_write(0.0f, 0.0f);
    hal_wheel_encoder_counts(&fw->wheel_last[0], &fw->wheel_last[1]);
    fw->x_m = cfg->origin_x_m;
    fw->y_m = cfg->origin_y_m;
    fw->yaw_rad = cfg->origin_yaw_rad;
    fw->cov[0] = cfg->origin_sigma[0] * cfg->origin_sigma[0];
    fw->cov[3] = cfg->origin_sigma[1] * cfg->origin_sigma[1];
    fw->cov[5] = cfg->origin_sigma[2] * cfg->origin_sigma[2];
    boot_notice_t b = {FW_VERSION, fw->boot_id, fw->boot_reason};
    uint8_t p[BOOT_PAYLOAD_SIZE];
    pack_boot(&b, p);
    send(fw, MSG_BOOT, 0, p, BOOT_PAYLOAD_SIZE);
    fw->reply_len = 0;
}
