/*
 * triscan-fw-decode: the firmware's receiver over the bytes of stdin, for the Python tests that
 * compare it with agent/mcu_protocol.py's Packetizer. Prints one line per accepted frame,
 *   frame <type> <seq> <payload hex>
 * then the counters:
 *   stats <frames> <garbage> <truncated> <crc_errors> <length_errors> <version_errors> <overflows> <bytes_skipped>
 */
#include <stdio.h>

#include "proto.h"

int main(void)
{
    static proto_rx_t rx;
    proto_frame_t f;
    int c;
    proto_rx_init(&rx);
    while ((c = getchar()) != EOF) {
        if (!proto_rx_byte(&rx, (uint8_t)c, &f))
            continue;
        printf("frame %u %u ", f.type, f.seq);
        for (uint16_t i = 0; i < f.length; i++)
            printf("%02x", f.payload[i]);
        printf("\n");
    }
    const proto_stats_t *s = &rx.stats;
    printf("stats %lu %lu %lu %lu %lu %lu %lu %lu\n", (unsigned long)s->frames, (unsigned long)s->garbage,
           (unsigned long)s->truncated, (unsigned long)s->crc_errors, (unsigned long)s->length_errors,
           (unsigned long)s->version_errors, (unsigned long)s->overflows, (unsigned long)s->bytes_skipped);
    return 0;
}
