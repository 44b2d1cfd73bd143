/* The machine's floor for bench_realtime.py: a cyclictest-like 1 kHz loop in C.
 *
 *   floor SECONDS PRIORITY   ->  one JSON line on stdout
 *
 * Absolute clock_nanosleep on CLOCK_MONOTONIC, SCHED_FIFO PRIORITY (0: normal
 * scheduling), memory locked; no Python, no ROS. Whatever makes this late is
 * the machine (the hypervisor, the kernel), not the simulator. Counts the
 * ticks later than 1, 2 and 10 ms (a missed deadline at 1 kHz, the issue's
 * max, a missed deadline at 100 Hz).
 */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <time.h>

static int cmp(const void *a, const void *b) {
    long x = *(const long *)a, y = *(const long *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: floor SECONDS PRIORITY\n");
        return 2;
    }
    long n = (long)(atof(argv[1]) * 1000.0);
    int prio = atoi(argv[2]);
    const char *how = "normal scheduling";
    if (prio > 0) {
        struct sched_param p = {.sched_priority = prio};
        how = sched_setscheduler(0, SCHED_FIFO, &p) == 0 ? "SCHED_FIFO" : "normal scheduling (SCHED_FIFO refused)";
    }
    mlockall(MCL_CURRENT | MCL_FUTURE);
    long *late = malloc((size_t)(n > 0 ? n : 1) * sizeof(long));
    if (!late) return 1;
    struct timespec t, now;
    clock_gettime(CLOCK_MONOTONIC, &t);
    long over1 = 0, over2 = 0, over10 = 0;
    for (long k = 0; k < n; k++) {
        t.tv_nsec += 1000000;
        if (t.tv_nsec >= 1000000000) { t.tv_nsec -= 1000000000; t.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        long l = (now.tv_sec - t.tv_sec) * 1000000000L + (now.tv_nsec - t.tv_nsec);
        late[k] = l;
        over1 += l > 1000000;
        over2 += l > 2000000;
        over10 += l > 10000000;
    }
    qsort(late, (size_t)n, sizeof(long), cmp);
    printf("{\"ticks\": %ld, \"p50_ms\": %.4f, \"p99_ms\": %.4f, \"p999_ms\": %.4f, \"max_ms\": %.3f, "
           "\"over_1ms\": %ld, \"over_2ms\": %ld, \"over_10ms\": %ld, \"scheduling\": \"%s %d\"}\n",
           n, late[n / 2] / 1e6, late[n * 99 / 100] / 1e6, late[n * 999 / 1000] / 1e6, late[n - 1] / 1e6,
           over1, over2, over10, how, prio);
    return 0;
}
