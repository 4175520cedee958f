/* cpppms_timing.h: a monotonic clock for the benchmarks (written by cpppms-ocp; do
 * not edit). The including file defines _POSIX_C_SOURCE 199309L before any include. */
#ifndef CPPPMS_TIMING_H
#define CPPPMS_TIMING_H

#include <time.h>

/* Monotonic seconds. */
static inline double cpppms_now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

#endif
