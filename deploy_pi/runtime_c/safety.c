/* deploy_pi/safety.py in C (see its docstring for the reasoning of every check). */
#include "safety.h"

#include <math.h>
#include <string.h>

static int bit_index(uint32_t f) {
  int i = 0;
  while (i < 31 && !(f & (1u << i))) ++i;
  return i < RT_NFAULT ? i : RT_NFAULT - 1;
}

static void reset_windows(safety_t *s) {
  s->bad[0] = s->bad[1] = s->bad[2] = 0;
  s->suspect = 0;
  s->drift = 0.0;
  s->drift_on = 0;
  s->drift_t = 0.0;
  s->track_on = s->stuck_on = 0;
  s->track_t0 = s->stuck_t0 = 0.0;
  s->stuck_lo = s->stuck_hi = 0.0;
}

void safety_init(safety_t *s, const rt_config *c) {
  int i;
  memset(s, 0, sizeof *s);
  s->c = c;
  for (i = 0; i < RT_NFAULT; ++i) s->reports[i].cycle = -1;
  reset_windows(s);
}

void safety_trip(safety_t *s, uint32_t fault, int64_t cycle, double t, double value) {
  if (!(s->latched & fault) && !(s->reported & fault)) {
    rt_report *r = &s->reports[bit_index(fault)];
    r->cycle = cycle;
    r->t = t;
    r->value = value;
    s->reported |= fault;
  }
  s->latched |= fault;
}

uint32_t safety_clear(safety_t *s) {
  uint32_t was = s->latched;
  s->latched = was & RT_F_RETURN; /* only a new return check can clear RETURN */
  reset_windows(s);
  return was;
}

static void debounced(safety_t *s, int idx, uint32_t fault, int bad, int64_t cycle, double t, double value) {
  int n = bad ? s->bad[idx] + 1 : 0;
  s->bad[idx] = n;
  if (n >= s->c->debounce) safety_trip(s, fault, cycle, t, value);
}

static void drift_update(safety_t *s, int64_t cycle, double t, double d) {
  /* first-order low-pass of theta1 - theta2 on good samples, exact for any step */
  double dt = s->drift_on ? t - s->drift_t : 0.0;
  s->drift_on = 1;
  s->drift_t = t;
  s->drift += (d - s->drift) * (-expm1(-fmax(dt, 0.0) / s->c->drift_time_s));
  if (fabs(s->drift) > s->c->drift_rad) safety_trip(s, RT_F_SENSOR_DRIFT, cycle, t, s->drift);
}

int safety_plausible(const rt_config *c, double v1, double v2, double a1, double a2) {
  return c->v_min_V <= v1 && v1 <= c->v_max_V && c->v_min_V <= v2 && v2 <= c->v_max_V &&
         fabs(a1 - a2) <= c->disagree_rad;
}

int safety_check_sensors(safety_t *s, int64_t cycle, double t, double v1, double v2, double a1, double a2) {
  const rt_config *c = s->c;
  /* "not (lo <= v <= hi)": a NaN voltage is out of range */
  int bad1 = !(c->v_min_V <= v1 && v1 <= c->v_max_V);
  int bad2 = !(c->v_min_V <= v2 && v2 <= c->v_max_V);
  double d = a1 - a2;
  int disagree = !(fabs(d) <= c->disagree_rad), bad;
  debounced(s, 0, RT_F_SENSOR1_RANGE, bad1, cycle, t, v1);
  debounced(s, 1, RT_F_SENSOR2_RANGE, bad2, cycle, t, v2);
  if (bad1 || bad2) { /* an out-of-range sensor is reported as such, not as a disagreement */
    disagree = 0;
    s->bad[2] = 0;
  } else {
    debounced(s, 2, RT_F_SENSOR_DISAGREE, disagree, cycle, t, fabs(d));
  }
  bad = bad1 || bad2 || disagree;
  if (!bad) drift_update(s, cycle, t, d);
  s->suspect = bad && s->latched == 0;
  return !bad && s->latched == 0;
}

int safety_check_output(safety_t *s, int64_t cycle, double t, int has_r, double r, double y, double u,
                        double lateness_s, double link_age_s) {
  const rt_config *c = s->c;
  double e;
  int at_stop;
  if (!(isfinite(u) && fabs(u) <= 100.0 + 1e-9)) safety_trip(s, RT_F_OUTPUT, cycle, t, u);
  if (lateness_s > c->overrun_s) safety_trip(s, RT_F_OVERRUN, cycle, t, lateness_s);
  if (c->link_timeout_s > 0 && link_age_s >= 0 && link_age_s > c->link_timeout_s)
    safety_trip(s, RT_F_LINK, cycle, t, link_age_s);
  if (s->suspect) return s->latched == 0;
  if (!has_r || s->latched != 0 || !isfinite(u)) {
    s->track_on = s->stuck_on = 0;
    return s->latched == 0;
  }
  e = r - y;
  if (fabs(e) > c->track_error_rad) {
    if (!s->track_on) {
      s->track_on = 1;
      s->track_t0 = t;
    } else if (t - s->track_t0 >= c->track_time_s) {
      safety_trip(s, RT_F_TRACKING, cycle, t, e);
    }
  } else {
    s->track_on = 0;
  }
  at_stop = (u > 0 && y >= c->theta_max - c->stop_margin_rad) || (u < 0 && y <= c->theta_min + c->stop_margin_rad);
  if (fabs(u) >= c->stuck_u_pct && fabs(e) > c->stuck_error_rad && !at_stop) {
    if (!s->stuck_on) {
      s->stuck_on = 1;
      s->stuck_t0 = t;
      s->stuck_lo = s->stuck_hi = y;
    } else {
      s->stuck_lo = fmin(s->stuck_lo, y);
      s->stuck_hi = fmax(s->stuck_hi, y);
      if (s->stuck_hi - s->stuck_lo > c->stuck_move_rad) {
        s->stuck_t0 = t;
        s->stuck_lo = s->stuck_hi = y;
      } else if (t - s->stuck_t0 >= c->stuck_time_s) {
        safety_trip(s, RT_F_STUCK, cycle, t, y);
      }
    }
  } else {
    s->stuck_on = 0;
  }
  return s->latched == 0;
}
