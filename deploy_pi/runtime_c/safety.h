/* The level-2 safety monitor of the C loop: deploy_pi/safety.py's SafetyMonitor, check for check
 * (same faults, thresholds, confirmation rules, suspect samples and fault codes). */
#ifndef THR_SAFETY_H
#define THR_SAFETY_H

#include <stdint.h>

#include "rt.h"

typedef struct {
  const rt_config *c;
  uint32_t latched, reported; /* reported: bits with a first report (kept across clear) */
  int suspect;                /* the last sample was bad but not (yet) confirmed */
  int bad[3];                 /* consecutive bad samples: sensor 1 range, sensor 2 range, disagreement */
  int track_on, stuck_on, drift_on;
  double track_t0, stuck_t0, stuck_lo, stuck_hi, drift, drift_t;
  rt_report reports[RT_NFAULT]; /* the first report of each fault bit */
} safety_t;

void safety_init(safety_t *s, const rt_config *c);
void safety_trip(safety_t *s, uint32_t fault, int64_t cycle, double t, double value);
uint32_t safety_clear(safety_t *s);
/* 1 when the sample is good and nothing is latched (only then may the law see it). */
/* Both voltages in range and the angles agreeing, no state (the reading a first law state may
 * be built from: deploy_pi/safety.py SafetyMonitor.plausible). */
int safety_plausible(const rt_config *c, double v1, double v2, double a1, double a2);
int safety_check_sensors(safety_t *s, int64_t cycle, double t, double v1, double v2, double a1, double a2);
/* has_r 0: no reference (not armed, or none given) - the tracking/stuck windows restart;
 * link_age_s < 0: not supervised.  1 when u may be applied. */
int safety_check_output(safety_t *s, int64_t cycle, double t, int has_r, double r, double y, double u,
                        double lateness_s, double link_age_s);

#endif
