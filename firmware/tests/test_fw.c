/*
 * C unit tests of the protocol codec: CRC check value, COBS round trips and edge blocks, the
 * worked examples of docs/mcu-protocol.md, the receiver's resynchronisation, and the golden
 * frames tests/data/mcu/NAME.bin (written by the Python codec, tools/mcu_golden.py): each file is
 * decoded to the values below and the values are encoded back to the file, byte for byte.
 * Usage: test_fw GOLDEN_DIR
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "proto.h"

static int failures, checks;

#define CHECK(cond, ...)                                  \
    do {                                                  \
        checks++;                                         \
        if (!(cond)) {                                    \
            failures++;                                   \
            printf("FAIL %s:%d: ", __FILE__, __LINE__);   \
            printf(__VA_ARGS__);                          \
            printf("\n");                                 \
        }                                                 \
    } while (0)

static size_t hex(const char *s, uint8_t *out)
{
    size_t n = 0;
    unsigned v;
    while (*s) {
        if (*s == ' ') {
            s++;
            continue;
        }
        sscanf(s, "%2x", &v);
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void test_crc(void)
{
    CHECK(crc16_ccitt_false((const uint8_t *)"123456789", 9, 0xFFFF) == 0x29B1, "CRC check value");
    CHECK(crc16_ccitt_false((const uint8_t *)"", 0, 0xFFFF) == 0xFFFF, "CRC of nothing");
}

static uint32_t rng = 12345;
static uint8_t rnd(void)
{
    rng = rng * 1103515245u + 12345u;
    return (uint8_t)(rng >> 16);
}

static void test_cobs(void)
{
    static uint8_t in[700], enc[720], dec[720];
    for (size_t n = 0; n <= 600; n += (n < 260 ? 1 : 37)) {
        for (int density = 0; density < 3; density++) {
            for (size_t i = 0; i < n; i++) {
                uint8_t b = rnd();
                in[i] = density == 0 ? (uint8_t)(b | 1) : (density == 1 ? b : (uint8_t)(b & 1));
            }
            size_t m = cobs_encode(in, n, enc);
            CHECK(m <= n + n / 254 + 1, "COBS overhead of %zu bytes: %zu", n, m);
            CHECK(memchr(enc, 0, m) == NULL, "a zero inside COBS of %zu bytes", n);
            int k = cobs_decode(enc, m, dec);
            CHECK(k == (int)n && memcmp(in, dec, n) == 0, "COBS round trip of %zu bytes (density %d)", n, density);
        }
    }
    uint8_t z[1] = {0}, bad[3] = {0x05, 0x11, 0x22};
    CHECK(cobs_decode(bad, 3, dec) < 0, "COBS block longer than the input");
    CHECK(cobs_decode(z, 1, dec) < 0, "a zero code");
    CHECK(cobs_decode(z, 0, dec) < 0, "nothing");
}

static void test_worked_examples(void)
{
    uint8_t want[64], got[64], p[16];
    size_t n;
    put_f32(p, 0.17453292f);
    n = hex("00 06 01 20 02 01 04 07 c2 b8 32 3e 1e a5 00", want);
    CHECK(proto_encode(MSG_SET_JOINT, 0x0102, p, 4, got) == n && memcmp(got, want, n) == 0, "SET_JOINT +10 deg");
    p[0] = MSG_SET_JOINT;
    joint_state_t j = {0.17453292f, 0.17453292f, 0};
    pack_joint_state(&j, p + 1);
    n = hex("00 06 01 80 02 01 0a 0a 20 c2 b8 32 3e c2 b8 32 3e 03 6e 9a 00", want);
    CHECK(proto_encode(MSG_ACK, 0x0102, p, 10, got) == n && memcmp(got, want, n) == 0, "ACK of SET_JOINT");
    uint8_t nk[2] = {MSG_SET_JOINT, NACK_BAD_VALUE};
    n = hex("00 06 01 81 03 01 02 05 20 03 29 da 00", want);
    CHECK(proto_encode(MSG_NACK, 0x0103, nk, 2, got) == n && memcmp(got, want, n) == 0, "NACK BAD_VALUE");
    uint8_t sl[4] = {1, 1, 0xe8, 0x03};
    n = hex("00 04 01 10 05 02 04 07 01 01 e8 03 61 7b 00", want);
    CHECK(proto_encode(MSG_SET_LASER, 5, sl, 4, got) == n && memcmp(got, want, n) == 0, "SET_LASER rear 1 mW");
}

static int feed(proto_rx_t *rx, const uint8_t *p, size_t n, proto_frame_t *last)
{
    int frames = 0;
    proto_frame_t f;
    for (size_t i = 0; i < n; i++)
        if (proto_rx_byte(rx, p[i], &f)) {
            frames++;
            *last = f;
        }
    return frames;
}

static void test_receiver(void)
{
    static proto_rx_t rx;
    proto_frame_t f;
    uint8_t wire[64], junk[400];
    size_t n = hex("00 06 01 20 02 01 04 07 c2 b8 32 3e 1e a5 00", wire);
    proto_rx_init(&rx);
    uint8_t noise[5] = {0x13, 0x37, 0x00, 0x42, 0x99};
    CHECK(feed(&rx, noise, 5, &f) == 0, "noise is no frame");
    CHECK(feed(&rx, wire, n, &f) == 1 && f.type == MSG_SET_JOINT && f.seq == 0x0102 && f.length == 4,
          "a frame after noise");
    CHECK(rx.stats.garbage + rx.stats.truncated + rx.stats.crc_errors >= 1, "the noise was counted");
    wire[9] ^= 0x01; /* a flipped payload bit */
    CHECK(feed(&rx, wire, n, &f) == 0 && rx.stats.crc_errors >= 1, "bad CRC dropped");
    wire[9] ^= 0x01;
    memset(junk, 0x55, sizeof junk);
    uint32_t overflows = rx.stats.overflows;
    CHECK(feed(&rx, junk, sizeof junk, &f) == 0 && rx.stats.overflows == overflows + 1, "overlong run dropped");
    CHECK(feed(&rx, wire, n, &f) == 1, "the next frame after an overlong run");
    uint32_t garbage = rx.stats.garbage;
    CHECK(feed(&rx, wire, 8, &f) == 0 && feed(&rx, wire, n, &f) == 1, "a cut frame costs only itself");
    CHECK(rx.stats.garbage == garbage + 1, "the cut frame was counted (its last COBS block is short)");
}

typedef struct {
    const char *name;
    uint8_t type;
    uint16_t seq;
    uint8_t payload[255];
    uint16_t n;
} golden_t;

static void add_body(golden_t *g, uint8_t cmd, const uint8_t *body, uint16_t n)
{
    g->payload[0] = cmd;
    memcpy(g->payload + 1, body, n);
    g->n = (uint16_t)(n + 1);
}

static int build_golden(golden_t *g)
{
    int k = 0;
    uint8_t b[64];
    laser_state_t rear = {1, 1, 1000}, front_keep = {0, 0, PROTO_POWER_UNCHANGED};
    joint_state_t j10 = {0.17453292519943295f, 0.17453292519943295f, 0};
    joint_state_t jm = {-0.04363323129985824f, -0.5235987755982988f, 1};
    odometry_pose_t o = {12345u, 0.5f, -0.25f, 0.3f, {1e-4f, 2e-6f, -3e-5f, 4e-4f, 5e-6f, 6e-3f}};
    mcu_status_t st = {8.1f, 31.5f, FAULT_LOW_BATTERY | FAULT_WATCHDOG_RESET, 3600500u};
    boot_notice_t boot = {1, 0xDEADBEEFu, BOOT_WATCHDOG};

    g[k] = (golden_t){"set_laser", MSG_SET_LASER, 5, {0}, 4};
    pack_laser_state(&rear, g[k++].payload);
    g[k] = (golden_t){"set_laser_keep_power", MSG_SET_LASER, 0xFFFF, {0}, 4};
    pack_laser_state(&front_keep, g[k++].payload);
    g[k] = (golden_t){"set_joint", MSG_SET_JOINT, 0x0102, {0}, 4};
    put_f32(g[k++].payload, 0.17453292519943295f);
    g[k++] = (golden_t){"read_joint", MSG_READ_JOINT, 7, {0}, 0};
    g[k] = (golden_t){"drive", MSG_DRIVE, 0x1234, {0}, 8};
    put_f32(g[k].payload, 0.05f);
    put_f32(g[k++].payload + 4, -0.25f);
    g[k++] = (golden_t){"stop", MSG_STOP, 0x00FE, {0}, 0};
    g[k++] = (golden_t){"read_odometry", MSG_READ_ODOMETRY, 0x0100, {0}, 0};
    g[k++] = (golden_t){"read_status", MSG_READ_STATUS, 0xABCD, {0}, 0};
    g[k++] = (golden_t){"reset", MSG_RESET, 0x8000, {0}, 0};
    g[k] = (golden_t){"ack_set_laser", MSG_ACK, 5, {0}, 0};
    pack_laser_state(&rear, b);
    add_body(&g[k++], MSG_SET_LASER, b, BODY_LASER_SIZE);
    g[k] = (golden_t){"ack_joint", MSG_ACK, 0x0102, {0}, 0};
    pack_joint_state(&j10, b);
    add_body(&g[k++], MSG_SET_JOINT, b, BODY_JOINT_SIZE);
    g[k] = (golden_t){"ack_read_joint_moving", MSG_ACK, 7, {0}, 0};
    pack_joint_state(&jm, b);
    add_body(&g[k++], MSG_READ_JOINT, b, BODY_JOINT_SIZE);
    g[k] = (golden_t){"ack_drive", MSG_ACK, 0x1234, {0}, 0};
    add_body(&g[k++], MSG_DRIVE, b, 0);
    g[k] = (golden_t){"ack_odometry", MSG_ACK, 0x0100, {0}, 0};
    pack_odometry(&o, b);
    add_body(&g[k++], MSG_READ_ODOMETRY, b, BODY_ODOMETRY_SIZE);
    g[k] = (golden_t){"ack_status", MSG_ACK, 0xABCD, {0}, 0};
    pack_status(&st, b);
    add_body(&g[k++], MSG_READ_STATUS, b, BODY_STATUS_SIZE);
    g[k] = (golden_t){"nack", MSG_NACK, 0x0103, {MSG_SET_JOINT, NACK_BAD_VALUE}, 2};
    k++;
    g[k] = (golden_t){"boot", MSG_BOOT, 0, {0}, BOOT_PAYLOAD_SIZE};
    pack_boot(&boot, g[k++].payload);
    g[k] = (golden_t){"unknown_long", 0x7F, 0x4242, {0}, 255};
    for (int i = 0; i < 255; i++)
        g[k].payload[i] = (uint8_t)(i % 255 + 1);
    k++;
    return k;
}

/* the decoded body equals the values: unpack, pack again, compare (floats bit for bit) */
static void check_body(const golden_t *g, const proto_frame_t *f)
{
    uint8_t again[64];
    const uint8_t *p = f->payload;
    uint16_t n = f->length;
    if (f->type == MSG_ACK && n > 1) {
        p++;
        n--;
        if (n == BODY_LASER_SIZE) {
            laser_state_t s;
            unpack_laser_state(p, &s);
            CHECK(s.scanner == 1 && s.on == 1 && s.power_uw == 1000, "%s: LaserState", g->name);
            pack_laser_state(&s, again);
        } else if (n == BODY_JOINT_SIZE) {
            joint_state_t s;
            unpack_joint_state(p, &s);
            CHECK(fabsf(s.target_rad) > 0.17f, "%s: JointState target %g", g->name, (double)s.target_rad);
            pack_joint_state(&s, again);
        } else if (n == BODY_ODOMETRY_SIZE) {
            odometry_pose_t s;
            unpack_odometry(p, &s);
            CHECK(s.stamp_ms == 12345u && s.x_m == 0.5f && s.y_m == -0.25f && s.yaw_rad == 0.3f &&
                      s.cov[0] == 1e-4f && s.cov[2] == -3e-5f && s.cov[5] == 6e-3f,
                  "%s: OdometryPose", g->name);
            pack_odometry(&s, again);
        } else if (n == BODY_STATUS_SIZE) {
            mcu_status_t s;
            unpack_status(p, &s);
            CHECK(s.battery_v == 8.1f && s.temperature_c == 31.5f && s.faults == 0x21u && s.uptime_ms == 3600500u,
                  "%s: McuStatus", g->name);
            pack_status(&s, again);
        } else {
            CHECK(0, "%s: unexpected ACK body of %u bytes", g->name, n);
            return;
        }
        CHECK(memcmp(again, p, n) == 0, "%s: body packs back to the same bytes", g->name);
    } else if (f->type == MSG_BOOT) {
        boot_notice_t s;
        unpack_boot(p, &s);
        CHECK(s.firmware_version == 1 && s.boot_id == 0xDEADBEEFu && s.reason == BOOT_WATCHDOG, "%s: BOOT", g->name);
    }
}

static void test_golden(const char *dir)
{
    static golden_t g[32];
    static proto_rx_t rx;
    int count = build_golden(g);
    for (int i = 0; i < count; i++) {
        char path[512];
        uint8_t file[600], mine[600];
        snprintf(path, sizeof path, "%s/%s.bin", dir, g[i].name);
        FILE *fp = fopen(path, "rb");
        CHECK(fp != NULL, "cannot open %s", path);
        if (!fp)
            continue;
        size_t n = fread(file, 1, sizeof file, fp);
        fclose(fp);
        size_t m = proto_encode(g[i].type, g[i].seq, g[i].payload, g[i].n, mine);
        CHECK(m == n && memcmp(mine, file, n) == 0, "%s: the C encoding differs from the file", g[i].name);
        proto_frame_t f;
        proto_rx_init(&rx);
        int frames = feed(&rx, file, n, &f);
        CHECK(frames == 1, "%s: %d frames decoded", g[i].name, frames);
        if (frames != 1)
            continue;
        CHECK(f.type == g[i].type && f.seq == g[i].seq && f.length == g[i].n &&
                  memcmp(f.payload, g[i].payload, g[i].n) == 0,
              "%s: decoded header or payload differs", g[i].name);
        check_body(&g[i], &f);
    }
    printf("golden frames: %d files from %s\n", count, dir);
}

int main(int argc, char **argv)
{
    test_crc();
    test_cobs();
    test_worked_examples();
    test_receiver();
    if (argc > 1)
        test_golden(argv[1]);
    else
        printf("no golden folder given: golden frames not checked\n");
    printf("%d checks, %d failures\n", checks, failures);
    return failures ? 1 : 0;
}
