/*
 * Host build: the firmware core on simulated hardware, on a Linux (POSIX) host.
 *
 * The serial line is stdin/stdout, an inherited file descriptor (--fd N, e.g. the master end
 * of a pseudo-terminal whose slave the agent opens), a new pseudo-terminal (--pty: its slave
 * path is printed on stdout) or a path (--port PATH). The hardware is simulated: camera frame
 * boundaries (VSYNC) on a fixed grid, a servo that travels at a finite speed with a 0.1 degree
 * encoder, two tracks with wheel encoders, a battery that drains, a watchdog. Faults can be
 * injected into the replies (--drop-at, --noise-at, ...; see usage()).
 *
 * --state PATH appends one text line per hardware event, for a renderer that needs to know
 * what the lasers and the joint do (all times CLOCK_MONOTONIC ns, as Python's monotonic_ns):
 *   H <frame_epoch_ns> <frame_period_ns> <wheel_base_m> <pid>   once at start
 *   B <t> <boot_id> <reason>          a BOOT notice was sent
 *   F <t>                             frame boundary t processed (all lines before it are final)
 *   L <t> <scanner> <on> <power_uw>   laser output from t on
 *   J <t> <start_rad> <target_rad> <speed_rad_s>   the servo travels from t on
 *   D <t> <left_m_s> <right_m_s>      true track speeds from t on
 *   C <t> <commands> <executed> <duplicates> <nacks> <bad_frames> <injected>   after each reply
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "fw.h"
#include "hal.h"

#define MAX_LIST 64
#define MAX_DELAYED 16
#define JOINT_COUNT 0.0017453292519943296 /* 0.1 degree, rad */

typedef struct { int n; long v[MAX_LIST]; } list_t;

static struct {
    int in_fd, out_fd;
    FILE *state;
    int64_t boot_ns, epoch_ns, period_ns, stamp_ns;
    uint64_t rng, fault_rng;
    uint8_t boot_reason;
    int restart_pending, hanging;
    int64_t booting_until_ns, last_kick_ns, watchdog_ns, boot_delay_ns;
    /* servo */
    double joint_speed, joint_t0_start, joint_target;
    int64_t joint_t0_ns;
    /* tracks */
    double wheel_speed[2], wheel_travel[2], slip[2];
    int64_t wheel_t_ns;
    double wheel_m_per_count, wheel_base;
    /* board */
    double battery_v, drain_v_s, temperature_c;
    /* faults, by reply index */
    list_t drop_at, noise_at, truncate_at, delay_at, hang_at;
    double drop_rate, noise_rate, truncate_rate;
    int noise_bytes;
    int64_t delay_ns;
    long replies, injected;
    int in_boot;
    struct { int64_t at; uint8_t n; uint8_t data[96]; } delayed[MAX_DELAYED];
    int n_delayed;
    fw_counters_t total; /* of the boots before this one */
    uint32_t total_bad;
} H;

static fw_t fw;
static fw_config_t cfg;

static int64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t stamp(void) { return H.stamp_ns ? H.stamp_ns : mono_ns(); }

static void state_line(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void state_line(const char *fmt, ...)
{
    if (!H.state)
        return;
    va_list ap;
    va_start(ap, fmt);
    vfprintf(H.state, fmt, ap);
    va_end(ap);
    fputc('\n', H.state);
    fflush(H.state);
}

static uint64_t xorshift(uint64_t *s)
{
    uint64_t x = *s;
    x ^= x << 13;
    x ^= x >> 7;
    x ^= x << 17;
    return *s = x;
}

static double uniform(uint64_t *s) { return (double)(xorshift(s) >> 11) / 9007199254740992.0; }

/* ------------------------------------------------------------------ simulated hardware */

static double joint_angle(int64_t t)
{
    double travel = H.joint_speed * (double)(t - H.joint_t0_ns) * 1e-9;
    double delta = H.joint_target - H.joint_t0_start;
    if (travel < 0)
        travel = 0;
    if (fabs(delta) <= travel)
        return H.joint_target;
    return H.joint_t0_start + copysign(travel, delta);
}

static void wheels_advance(int64_t t)
{
    double dt = (double)(t - H.wheel_t_ns) * 1e-9;
    for (int i = 0; i < 2; i++)
        H.wheel_travel[i] += H.wheel_speed[i] * dt;
    H.wheel_t_ns = t;
}

uint32_t hal_millis(void) { return (uint32_t)((mono_ns() - H.boot_ns) / 1000000LL); }

static void write_all(const uint8_t *p, size_t n)
{
    while (n) {
        ssize_t k = write(H.out_fd, p, n);
        if (k < 0 && errno == EINTR)
            continue;
        if (k <= 0) /* nobody reads (EAGAIN, EIO): dropped, as a UART overrun */
            return;
        p += k;
        n -= (size_t)k;
    }
}

static int listed(const list_t *l, long i)
{
    for (int k = 0; k < l->n; k++)
        if (l->v[k] == i)
            return 1;
    return 0;
}

static void restart_begin(uint8_t reason);

void hal_serial_write(const uint8_t *data, uint16_t n)
{
    if (H.in_boot) {
        write_all(data, n);
        return;
    }
    long i = H.replies++;
    uint8_t buf[96 + 64];
    size_t m = n;
    memcpy(buf, data, n);
    /* always draw, so a run is repeatable */
    double r_drop = uniform(&H.fault_rng), r_trunc = uniform(&H.fault_rng), r_noise = uniform(&H.fault_rng);
    int drop = listed(&H.drop_at, i) || r_drop < H.drop_rate;
    int trunc = listed(&H.truncate_at, i) || r_trunc < H.truncate_rate;
    int noise = listed(&H.noise_at, i) || r_noise < H.noise_rate;
    int delay = listed(&H.delay_at, i);
    if (listed(&H.hang_at, i)) { /* the main loop stops: no reply, no watchdog kick */
        H.hanging = 1;
        H.injected++;
        return;
    }
    if (drop) {
        H.injected++;
        return;
    }
    if (trunc && m > 3) {
        m = 2 + (size_t)(xorshift(&H.fault_rng) % (m - 3));
        H.injected++;
    }
    if (noise) {
        size_t at = (size_t)(xorshift(&H.fault_rng) % (m + 1));
        int k = H.noise_bytes > 64 ? 64 : H.noise_bytes;
        memmove(buf + at + k, buf + at, m - at);
        for (int j = 0; j < k; j++)
            buf[at + j] = (uint8_t)xorshift(&H.fault_rng);
        m += (size_t)k;
        H.injected++;
    }
    if (delay && H.n_delayed < MAX_DELAYED && m <= sizeof H.delayed[0].data) {
        H.delayed[H.n_delayed].at = mono_ns() + H.delay_ns;
        H.delayed[H.n_delayed].n = (uint8_t)m;
        memcpy(H.delayed[H.n_delayed].data, buf, m);
        H.n_delayed++;
        H.injected++;
        return;
    }
    write_all(buf, m);
}

void hal_laser_write(uint8_t scanner, uint8_t on, uint16_t power_uw)
{
    state_line("L %lld %u %u %u", (long long)stamp(), scanner, on, power_uw);
}

void hal_joint_servo_write(float target_rad)
{
    int64_t t = mono_ns();
    H.joint_t0_start = joint_angle(t);
    H.joint_t0_ns = t;
    H.joint_target = (double)target_rad;
    state_line("J %lld %.9f %.9f %.9f", (long long)t, H.joint_t0_start, H.joint_target, H.joint_speed);
}

int32_t hal_joint_encoder_counts(void) { return (int32_t)lround(joint_angle(mono_ns()) / JOINT_COUNT); }

void hal_motors_write(float left_m_s, float right_m_s)
{
    int64_t t = mono_ns();
    wheels_advance(t);
    H.wheel_speed[0] = left_m_s;
    H.wheel_speed[1] = right_m_s;
    /* the encoders count the commanded travel; the ground moves with some slip */
    state_line("D %lld %.9f %.9f", (long long)t, left_m_s * (1.0 + H.slip[0]), right_m_s * (1.0 + H.slip[1]));
}

void hal_wheel_encoder_counts(int32_t *left, int32_t *right)
{
    wheels_advance(mono_ns());
    *left = (int32_t)floor(H.wheel_travel[0] / H.wheel_m_per_count);
    *right = (int32_t)floor(H.wheel_travel[1] / H.wheel_m_per_count);
}

float hal_battery_v(void) { return (float)(H.battery_v - H.drain_v_s * hal_millis() * 1e-3); }
float hal_temperature_c(void) { return (float)H.temperature_c; }
void hal_watchdog_kick(void) { H.last_kick_ns = mono_ns(); }
uint8_t hal_boot_reason(void) { return H.boot_reason; }
uint32_t hal_random32(void) { return (uint32_t)(xorshift(&H.rng) >> 16); }
void hal_restart(void) { H.restart_pending = 1; }

/* ------------------------------------------------------------------ boot */

static uint32_t bad_frames(void)
{
    const proto_stats_t *s = &fw.rx.stats;
    return s->garbage + s->truncated + s->crc_errors + s->length_errors + s->version_errors + s->overflows;
}

static void boot_now(uint8_t reason)
{
    H.total.commands += fw.counters.commands;
    H.total.executed += fw.counters.executed;
    H.total.duplicates += fw.counters.duplicates;
    H.total.nacks += fw.counters.nacks;
    H.total_bad += bad_frames();
    H.boot_ns = mono_ns();
    H.boot_reason = reason;
    H.restart_pending = H.hanging = 0;
    H.booting_until_ns = 0;
    H.last_kick_ns = H.boot_ns;
    H.in_boot = 1;
    fw_init(&fw, &cfg);
    H.in_boot = 0;
    state_line("B %lld %lu %u", (long long)mono_ns(), (unsigned long)fw.boot_id, reason);
}

/* the MCU stops at once (its pins go to their reset state); it is back after the boot time */
static void restart_begin(uint8_t reason)
{
    int64_t t = mono_ns();
    for (uint8_t s = 0; s < 2; s++)
        hal_laser_write(s, 0, cfg.laser_default_uw);
    hal_motors_write(0.0f, 0.0f);
    hal_joint_servo_write((float)joint_angle(t));
    H.n_delayed = 0;
    H.boot_reason = reason;
    H.booting_until_ns = t + H.boot_delay_ns;
    if (H.booting_until_ns == t)
        H.booting_until_ns = t + 1;
    H.restart_pending = 0;
    H.hanging = 0;
}

/* ------------------------------------------------------------------ command line */

static void usage(void)
{
    fprintf(stderr,
            "usage: triscan-fw-host [--fd N | --pty | --port PATH] [--state PATH] [options]\n"
            "  serial: stdin/stdout by default; --fd N an inherited descriptor (a pty master);\n"
            "          --pty opens a pseudo-terminal and prints its slave path; --port PATH opens a tty\n"
            "  --frame-period-ns N (33333333)  --frame-epoch-ns T (now)   camera VSYNC grid\n"
            "  --seed N  --boot-ms MS (50)  --watchdog-ms MS (250)  --boot-reason power_on|command|watchdog|brown_out\n"
            "  --joint-rad A (0)  --joint-speed-dps D (60)  --settle-ms MS (20)\n"
            "  --laser-uw P (1000)  --laser-max-uw P (5000)  --max-v M/S (0.2)  --max-omega RAD/S (2)\n"
            "  --pose X,Y,YAW  --sigma SX,SY,SYAW  --slip-sigma S (0)\n"
            "  --battery-v V (8.2)  --battery-drain-v-s V (1e-4)  --low-battery-v V (6.8)  --temperature-c C (31)\n"
            "  faults, by reply index (0-based, retries count): --drop-at I,J  --noise-at  --truncate-at\n"
            "  --delay-at (--delay-ms 300)  --hang-at (stops serving; the watchdog restarts it)\n"
            "  --drop-rate R  --noise-rate R  --truncate-rate R  --noise-bytes N (8)\n"
            "example: triscan-fw-host --pty --state /tmp/mcu-state.txt\n");
}

static int parse_list(const char *s, list_t *l)
{
    char *end;
    l->n = 0;
    while (*s) {
        if (l->n == MAX_LIST)
            return -1;
        l->v[l->n++] = strtol(s, &end, 10);
        if (end == s)
            return -1;
        s = *end == ',' ? end + 1 : end;
        if (*end && *end != ',')
            return -1;
    }
    return 0;
}

static int parse_triple(const char *s, float v[3])
{
    return sscanf(s, "%f,%f,%f", &v[0], &v[1], &v[2]) == 3 ? 0 : -1;
}

static int open_pty(void)
{
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) < 0 || unlockpt(m) < 0)
        return -1;
    const char *name = ptsname(m);
    int s = open(name, O_RDWR | O_NOCTTY);
    if (s < 0)
        return -1;
    struct termios t;
    tcgetattr(s, &t);
    cfmakeraw(&t);
    tcsetattr(s, TCSANOW, &t);
    tcgetattr(m, &t);
    cfmakeraw(&t);
    tcsetattr(m, TCSANOW, &t);
    printf("%s\n", name); /* the slave stays open here too: the master never sees a hang-up */
    fflush(stdout);
    return m;
}

int main(int argc, char **argv)
{
    fw_default_config(&cfg);
    H.in_fd = 0;
    H.out_fd = 1;
    H.period_ns = 33333333;
    H.epoch_ns = -1;
    H.boot_delay_ns = 50000000;
    H.watchdog_ns = 250000000;
    H.joint_speed = 60.0 * M_PI / 180.0;
    H.wheel_m_per_count = cfg.wheel_m_per_count;
    H.wheel_base = cfg.wheel_base_m;
    H.battery_v = 8.2;
    H.drain_v_s = 1e-4;
    H.temperature_c = 31.0;
    H.noise_bytes = 8;
    H.delay_ns = 300000000;
    uint64_t seed = (uint64_t)mono_ns() ^ ((uint64_t)getpid() << 32);
    double slip_sigma = 0.0, joint0 = 0.0;
    const char *state_path = NULL, *port = NULL;
    int use_pty = 0;
    uint8_t reason = BOOT_POWER_ON;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        int bad = 0;
#define OPT(name) (strcmp(a, name) == 0 && v && (++i, 1))
        if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
            usage();
            return 0;
        } else if (strcmp(a, "--pty") == 0) {
            use_pty = 1;
        } else if (OPT("--fd")) {
            H.in_fd = H.out_fd = atoi(v);
        } else if (OPT("--port")) {
            port = v;
        } else if (OPT("--state")) {
            state_path = v;
        } else if (OPT("--frame-period-ns")) {
            H.period_ns = atoll(v);
            bad = H.period_ns <= 0;
        } else if (OPT("--frame-epoch-ns")) {
            H.epoch_ns = atoll(v);
        } else if (OPT("--seed")) {
            seed = strtoull(v, NULL, 10) * 0x9E3779B97F4A7C15ull + 1;
        } else if (OPT("--boot-ms")) {
            H.boot_delay_ns = (int64_t)(atof(v) * 1e6);
        } else if (OPT("--watchdog-ms")) {
            H.watchdog_ns = (int64_t)(atof(v) * 1e6);
            bad = H.watchdog_ns <= 0;
        } else if (OPT("--boot-reason")) {
            const char *names[] = {"power_on", "command", "watchdog", "brown_out"};
            bad = 1;
            for (uint8_t k = 0; k < 4; k++)
                if (strcmp(v, names[k]) == 0)
                    reason = k, bad = 0;
        } else if (OPT("--joint-rad")) {
            joint0 = atof(v);
        } else if (OPT("--joint-speed-dps")) {
            H.joint_speed = atof(v) * M_PI / 180.0;
            bad = !(H.joint_speed > 0);
        } else if (OPT("--settle-ms")) {
            cfg.joint_settle_ms = (uint16_t)atoi(v);
        } else if (OPT("--laser-uw")) {
            cfg.laser_default_uw = (uint16_t)atoi(v);
        } else if (OPT("--laser-max-uw")) {
            cfg.laser_max_uw = (uint16_t)atoi(v);
        } else if (OPT("--max-v")) {
            cfg.max_v_m_s = (float)atof(v);
        } else if (OPT("--max-omega")) {
            cfg.max_omega_rad_s = (float)atof(v);
        } else if (OPT("--pose")) {
            float p[3];
            bad = parse_triple(v, p);
            cfg.origin_x_m = p[0], cfg.origin_y_m = p[1], cfg.origin_yaw_rad = p[2];
        } else if (OPT("--sigma")) {
            bad = parse_triple(v, cfg.origin_sigma);
        } else if (OPT("--slip-sigma")) {
            slip_sigma = atof(v);
        } else if (OPT("--battery-v")) {
            H.battery_v = atof(v);
        } else if (OPT("--battery-drain-v-s")) {
            H.drain_v_s = atof(v);
        } else if (OPT("--low-battery-v")) {
            cfg.low_battery_v = (float)atof(v);
        } else if (OPT("--temperature-c")) {
            H.temperature_c = atof(v);
        } else if (OPT("--drop-at")) {
            bad = parse_list(v, &H.drop_at);
        } else if (OPT("--noise-at")) {
            bad = parse_list(v, &H.noise_at);
        } else if (OPT("--truncate-at")) {
            bad = parse_list(v, &H.truncate_at);
        } else if (OPT("--delay-at")) {
            bad = parse_list(v, &H.delay_at);
        } else if (OPT("--hang-at")) {
            bad = parse_list(v, &H.hang_at);
        } else if (OPT("--delay-ms")) {
            H.delay_ns = (int64_t)(atof(v) * 1e6);
        } else if (OPT("--drop-rate")) {
            H.drop_rate = atof(v);
        } else if (OPT("--noise-rate")) {
            H.noise_rate = atof(v);
        } else if (OPT("--truncate-rate")) {
            H.truncate_rate = atof(v);
        } else if (OPT("--noise-bytes")) {
            H.noise_bytes = atoi(v);
            bad = H.noise_bytes < 1;
        } else {
            fprintf(stderr, "triscan-fw-host: unknown option or missing value: %s\n", a);
            usage();
            return 2;
        }
#undef OPT
        if (bad) {
            fprintf(stderr, "triscan-fw-host: bad value for %s: %s\n", a, v ? v : "");
            return 2;
        }
    }
    if (use_pty) {
        H.in_fd = H.out_fd = open_pty();
        if (H.in_fd < 0) {
            perror("triscan-fw-host: --pty");
            return 1;
        }
    } else if (port) {
        H.in_fd = H.out_fd = open(port, O_RDWR | O_NOCTTY);
        if (H.in_fd < 0) {
            fprintf(stderr, "triscan-fw-host: cannot open --port %s: %s\n", port, strerror(errno));
            return 1;
        }
    }
    if (state_path) {
        H.state = fopen(state_path, "a");
        if (!H.state) {
            fprintf(stderr, "triscan-fw-host: cannot open --state %s: %s\n", state_path, strerror(errno));
            return 1;
        }
    }
    signal(SIGPIPE, SIG_IGN);
    fcntl(H.out_fd, F_SETFL, fcntl(H.out_fd, F_GETFL) | O_NONBLOCK);
    if (H.in_fd != H.out_fd)
        fcntl(H.in_fd, F_SETFL, fcntl(H.in_fd, F_GETFL) | O_NONBLOCK);
    H.fault_rng = (seed ^ 0xD1B54A32D192ED03ull) | 1;
    H.rng = seed | 1;
    for (int i = 0; i < 2; i++) { /* a small Box-Muller slip per track, seeded */
        double u1 = uniform(&H.rng) + 1e-12, u2 = uniform(&H.rng);
        H.slip[i] = slip_sigma * sqrt(-2.0 * log(u1)) * cos(2.0 * M_PI * u2);
    }
    /* boot ids: fresh at every power-on, as the AVR's EEPROM boot counter makes them */
    H.rng = (seed ^ (uint64_t)mono_ns() ^ ((uint64_t)getpid() << 40)) | 1;
    int64_t now = mono_ns();
    if (H.epoch_ns < 0)
        H.epoch_ns = now;
    H.joint_t0_ns = H.wheel_t_ns = now;
    H.joint_t0_start = H.joint_target = joint0;
    state_line("H %lld %lld %.9f %d", (long long)H.epoch_ns, (long long)H.period_ns, (double)cfg.wheel_base_m,
               (int)getpid());
    boot_now(reason);

    int64_t next_frame = H.epoch_ns + ((now - H.epoch_ns) / H.period_ns + 1) * H.period_ns;
    int64_t next_poll = now;
    const int64_t poll_ns = 5000000;
    uint8_t buf[512];
    for (;;) {
        now = mono_ns();
        if (H.booting_until_ns && now >= H.booting_until_ns)
            boot_now(H.boot_reason);
        if (!H.booting_until_ns && now - H.last_kick_ns > H.watchdog_ns) {
            fprintf(stderr, "triscan-fw-host: watchdog: no kick for %lld ms, restarting\n",
                    (long long)((now - H.last_kick_ns) / 1000000));
            restart_begin(BOOT_WATCHDOG);
        }
        if (H.restart_pending)
            restart_begin(BOOT_COMMAND);
        if (now >= next_frame) {
            int64_t t = H.epoch_ns + ((now - H.epoch_ns) / H.period_ns) * H.period_ns;
            H.stamp_ns = t;
            if (!H.booting_until_ns && !H.hanging) {
                fw_frame_boundary(&fw, 0);
                fw_frame_boundary(&fw, 1);
            }
            H.stamp_ns = 0;
            state_line("F %lld", (long long)t);
            next_frame = t + H.period_ns;
        }
        if (now >= next_poll) {
            if (!H.booting_until_ns && !H.hanging)
                fw_poll(&fw);
            next_poll = now + poll_ns;
        }
        for (int k = 0; k < H.n_delayed;) {
            if (H.delayed[k].at <= now) {
                write_all(H.delayed[k].data, H.delayed[k].n);
                H.delayed[k] = H.delayed[--H.n_delayed];
            } else {
                k++;
            }
        }
        int64_t wake = next_frame < next_poll ? next_frame : next_poll;
        if (H.booting_until_ns && H.booting_until_ns < wake)
            wake = H.booting_until_ns;
        for (int k = 0; k < H.n_delayed; k++)
            if (H.delayed[k].at < wake)
                wake = H.delayed[k].at;
        int64_t wait = wake - mono_ns();
        if (wait < 0)
            wait = 0;
        struct pollfd pfd = {H.in_fd, POLLIN, 0};
        struct timespec ts = {(time_t)(wait / 1000000000LL), (long)(wait % 1000000000LL)};
        int r = ppoll(&pfd, 1, &ts, NULL);
        if (r < 0 && errno != EINTR)
            return 1;
        if (r <= 0)
            continue;
        if (pfd.revents & POLLIN) {
            /* A VSYNC that passed while this process waited for the CPU comes first, as its interrupt
             * would on the AVR: a command read after a boundary takes effect at the next one, never at
             * one already past (under load the boundary was stamped before the command was sent). */
            if (mono_ns() >= next_frame)
                continue;
            ssize_t n = read(H.in_fd, buf, sizeof buf);
            if (n > 0) {
                if (!H.booting_until_ns && !H.hanging) {
                    long before = H.replies;
                    uint32_t bad_before = bad_frames();
                    fw_receive(&fw, buf, (uint16_t)n);
                    if (H.replies != before || bad_frames() != bad_before)
                        state_line("C %lld %lu %lu %lu %lu %lu %ld", (long long)mono_ns(),
                                   (unsigned long)(H.total.commands + fw.counters.commands),
                                   (unsigned long)(H.total.executed + fw.counters.executed),
                                   (unsigned long)(H.total.duplicates + fw.counters.duplicates),
                                   (unsigned long)(H.total.nacks + fw.counters.nacks),
                                   (unsigned long)(H.total_bad + bad_frames()), H.injected);
                }
                continue;
            }
            if (n == 0 && H.in_fd == 0)
                return 0; /* stdin closed */
        }
        if (pfd.revents & (POLLHUP | POLLERR)) { /* no slave end open: wait for one */
            struct timespec pause = {0, 10000000};
            nanosleep(&pause, NULL);
        }
    }
}
