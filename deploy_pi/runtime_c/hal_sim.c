/* The simulated back-end: deploy_pi/sim.py in C.
 *
 *  - the plant: mpc_throttle.model.plant_py's substep (stick test, RK4 while sliding, a stop at a
 *    velocity reversal, inelastic end stops), advanced lazily to the clock in whole substeps with
 *    the duty the pins last set (SimThrottle.sync);
 *  - two ADS1115 in continuous mode (0x48: sensor 1, 0x49: sensor 2): a conversion completes
 *    every 1/rate after the configuration; its code is the sensor voltage plus Gaussian noise of
 *    190 uV * sqrt(rate/860), rounded half to even to the LSB (FSR/2^15) and clipped to 16 bits.
 *    The noise is Python's random.Random(seed * 7919 + address).gauss (MT19937, the same stream
 *    as FakeADS1115), so the C and the Python sim give the same codes at the same times;
 *  - the bridge pins: the plant sees +duty with IN1 only, -duty with IN2 only, else 0 (coast);
 *    the pins are also published in the shared block, where the supervisor can coast them;
 *  - time: CLOCK_MONOTONIC, or virtual time (cfg.sim_virtual: sleeping jumps to the deadline and
 *    every reading of the clock moves it on by 100 ns, like deploy_pi.sim.VirtualClock).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

#include "hal.h"
#include "rt.h"

/* ---------------------------------------------------------------- MT19937 (Python's random) */
typedef struct {
  uint32_t mt[624];
  int mti;
  int has_next;
  double gauss_next;
} mt_t;

static void mt_init_genrand(mt_t *m, uint32_t s) {
  int i;
  m->mt[0] = s;
  for (i = 1; i < 624; i++) m->mt[i] = 1812433253u * (m->mt[i - 1] ^ (m->mt[i - 1] >> 30)) + (uint32_t)i;
  m->mti = 624;
}

static void mt_seed(mt_t *m, uint32_t key) { /* random.seed(n) for 0 <= n < 2**32: init_by_array([n]) */
  int i = 1, j = 0, k;
  mt_init_genrand(m, 19650218u);
  for (k = 624; k; k--) {
    m->mt[i] = (m->mt[i] ^ ((m->mt[i - 1] ^ (m->mt[i - 1] >> 30)) * 1664525u)) + key + (uint32_t)j;
    i++;
    j = 0;
    if (i >= 624) {
      m->mt[0] = m->mt[623];
      i = 1;
    }
  }
  for (k = 623; k; k--) {
    m->mt[i] = (m->mt[i] ^ ((m->mt[i - 1] ^ (m->mt[i - 1] >> 30)) * 1566083941u)) - (uint32_t)i;
    i++;
    if (i >= 624) {
      m->mt[0] = m->mt[623];
      i = 1;
    }
  }
  m->mt[0] = 0x80000000u;
  m->has_next = 0;
}

static uint32_t mt_next(mt_t *m) {
  uint32_t y;
  static const uint32_t mag01[2] = {0x0u, 0x9908b0dfu};
  if (m->mti >= 624) {
    int kk;
    for (kk = 0; kk < 624 - 397; kk++) {
      y = (m->mt[kk] & 0x80000000u) | (m->mt[kk + 1] & 0x7fffffffu);
      m->mt[kk] = m->mt[kk + 397] ^ (y >> 1) ^ mag01[y & 1u];
    }
    for (; kk < 623; kk++) {
      y = (m->mt[kk] & 0x80000000u) | (m->mt[kk + 1] & 0x7fffffffu);
      m->mt[kk] = m->mt[kk + (397 - 624)] ^ (y >> 1) ^ mag01[y & 1u];
    }
    y = (m->mt[623] & 0x80000000u) | (m->mt[0] & 0x7fffffffu);
    m->mt[623] = m->mt[396] ^ (y >> 1) ^ mag01[y & 1u];
    m->mti = 0;
  }
  y = m->mt[m->mti++];
  y ^= (y >> 11);
  y ^= (y << 7) & 0x9d2c5680u;
  y ^= (y << 15) & 0xefc60000u;
  y ^= (y >> 18);
  return y;
}

static double mt_random(mt_t *m) {
  uint32_t a = mt_next(m) >> 5, b = mt_next(m) >> 6;
  return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0);
}

static double mt_gauss(mt_t *m, double sigma) {
  double z;
  if (m->has_next) {
    z = m->gauss_next;
    m->has_next = 0;
  } else {
    double x2pi = mt_random(m) * 2.0 * M_PI;
    double g2rad = sqrt(-2.0 * log(1.0 - mt_random(m)));
    z = cos(x2pi) * g2rad;
    m->gauss_next = sin(x2pi) * g2rad;
    m->has_next = 1;
  }
  return z * sigma;
}

/* ---------------------------------------------------------------- the plant (plant_py) */
typedef struct {
  double J, K, K_fv, T_c, lhm, lhp, mm, mp, km, kp, th_min, th_max;
} plant_p;

static double spring(const plant_p *p, double th) { /* spring_torque_scalar */
  if (th > p->lhp) return p->mp + p->kp * (th - p->lhp);
  if (th < p->lhm) return -p->mm - p->km * (p->lhm - th);
  return -p->mm + (p->mp + p->mm) * (th - p->lhm) / (p->lhp - p->lhm);
}

static double sgn(double x) { return x > 0.0 ? 1.0 : (x < 0.0 ? -1.0 : 0.0); }

/* One substep of length h [s] at duty u [%] (substep_py, line for line). */
void sim_substep(const double *pp, double *theta, double *omega, double u, double h) {
  const plant_p *p = (const plant_p *)pp;
  double th = *theta, om = *omega, Tu = p->K * u, T0 = Tu - spring(p, th), s, Tf, a1, w2, a2, w3, a3, w4, a4, th1,
         om1;
  if (om == 0.0 && fabs(T0) <= p->T_c) {
    *omega = 0.0;
    return;
  }
  s = om != 0.0 ? sgn(om) : sgn(T0);
  Tf = p->T_c * s;
  a1 = (Tu - spring(p, th) - p->K_fv * om - Tf) / p->J;
  w2 = om + 0.5 * h * a1;
  a2 = (Tu - spring(p, th + 0.5 * h * om) - p->K_fv * w2 - Tf) / p->J;
  w3 = om + 0.5 * h * a2;
  a3 = (Tu - spring(p, th + 0.5 * h * w2) - p->K_fv * w3 - Tf) / p->J;
  w4 = om + h * a3;
  a4 = (Tu - spring(p, th + h * w3) - p->K_fv * w4 - Tf) / p->J;
  th1 = th + h / 6.0 * (om + 2.0 * w2 + 2.0 * w3 + w4);
  om1 = om + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
  if (om != 0.0 && om1 * s < 0.0 && p->T_c > 0.0) {
    double frac = om / (om - om1);
    th1 = th + 0.5 * om * frac * h;
    om1 = 0.0;
  }
  if (th1 >= p->th_max) {
    th1 = p->th_max;
    if (om1 > 0.0) om1 = 0.0;
  } else if (th1 <= p->th_min) {
    th1 = p->th_min;
    if (om1 < 0.0) om1 = 0.0;
  }
  *theta = th1;
  *omega = om1;
}

/* PlantPy.advance: n substeps of h with u saturated to +-100 %. */
double sim_advance(const double *pp, double *theta, double *omega, double u, double h, long n) {
  long i;
  u = u < -100.0 ? -100.0 : (u > 100.0 ? 100.0 : u);
  for (i = 0; i < n; ++i) sim_substep(pp, theta, omega, u, h);
  return *theta;
}

/* ---------------------------------------------------------------- the simulated rig */
typedef struct {
  int addr;
  mt_t rng;
  uint64_t t_start_ns;
  long completed;
  int32_t code;
} ads_t;

static struct {
  rt_shm *S;
  double params[12];
  double pot[4];
  double theta, omega, h, u;
  uint64_t t_last_ns;
  int stuck, i2c_fail, virt, in1, in2;
  double duty;
  int override_on[2], link_sim, link_silent, frame_pending, drift_on, drift_sensor;
  long i2c_fail_left;
  double drift_rate, drift_t0;
  double override_v[2];
  uint64_t vt; /* virtual time [ns] */
  int rate;
  ads_t ads[2];
  char err[256];
} sim;

const char *hal_error(void) { return sim.err; }

uint64_t hal_now_ns(void) {
  if (sim.virt) {
    sim.vt += 100; /* every reading moves virtual time on (a spin-wait ends) */
    return sim.vt;
  }
  return rt_now_ns();
}

void hal_sleep_until_ns(uint64_t t_ns) {
  if (sim.virt) {
    if (t_ns > sim.vt) sim.vt = t_ns;
    return;
  }
  {
    struct timespec ts;
    ts.tv_sec = (time_t)(t_ns / 1000000000ull);
    ts.tv_nsec = (long)(t_ns % 1000000000ull);
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
  }
}

static double sync_plant(void) {
  uint64_t now = hal_now_ns();
  double dt = (double)(now - sim.t_last_ns) * 1e-9;
  long n = (long)(dt / sim.h);
  if (n > 0) {
    if (sim.stuck)
      sim.omega = 0.0;
    else
      sim_advance(sim.params, &sim.theta, &sim.omega, sim.u, sim.h, n);
    sim.t_last_ns += (uint64_t)llround((double)n * sim.h * 1e9);
  }
  return sim.theta;
}

static double volts(int sensor) {
  double th;
  if (sim.override_on[sensor]) return sim.override_v[sensor];
  th = sync_plant();
  return sim.pot[2 * sensor] + sim.pot[2 * sensor + 1] * th;
}

static void pins_changed(void) {
  double u = 0.0;
  if (sim.in1 && !sim.in2) u = sim.duty;
  if (sim.in2 && !sim.in1) u = -sim.duty;
  sync_plant();
  sim.u = u < -100.0 ? -100.0 : (u > 100.0 ? 100.0 : u);
  if (sim.S != NULL) {
    atomic_store(&sim.S->pin_in1, sim.in1);
    atomic_store(&sim.S->pin_in2, sim.in2);
    atomic_store(&sim.S->duty_micro, (int64_t)llround(sim.duty * 1e6));
  }
}

int hal_open(rt_shm *S, const hal_options *o) {
  const rt_config *c = &S->cfg;
  int i;
  memset(&sim, 0, sizeof sim);
  sim.S = S;
  memcpy(sim.params, c->sim_params, sizeof sim.params);
  memcpy(sim.pot, c->sim_pot, sizeof sim.pot);
  sim.theta = c->sim_theta0;
  sim.h = c->sim_substep > 0 ? c->sim_substep : 2e-4;
  sim.virt = c->sim_virtual != 0;
  sim.vt = 1000000000000ull; /* 1000 s, as VirtualClock */
  sim.rate = o->rate_sps;
  if (!(sim.params[0] > 0 && sim.params[1] > 0)) {
    snprintf(sim.err, sizeof sim.err, "the simulated plant has no parameters (J, K must be > 0)");
    return -1;
  }
  sim.t_last_ns = hal_now_ns();
  for (i = 0; i < c->n_inject && i < RT_NINJECT; ++i) sim.link_sim |= c->inject[i].kind == RT_INJ_LINK_SILENT;
  for (i = 0; i < 2; ++i) {
    ads_t *a = &sim.ads[i];
    a->addr = i == 0 ? o->addr1 : o->addr2;
    mt_seed(&a->rng, (uint32_t)(c->sim_seed * 7919 + a->addr));
    a->t_start_ns = hal_now_ns(); /* configure(): the config write restarts conversions */
    a->completed = 0;
    a->code = 0;
  }
  return 0;
}

static int32_t ads_read(ads_t *a, int sensor) {
  uint64_t now = hal_now_ns();
  long n = (long)((double)(now - a->t_start_ns) * 1e-9 * sim.rate);
  if (n > a->completed) {
    const double fsr = 6.144, lsb = fsr / 32768.0;
    double noise = 190e-6 * sqrt(sim.rate / 860.0) * fmax(fsr / 6.144, 1e-3);
    double v = volts(sensor);
    double code = nearbyint((v + mt_gauss(&a->rng, noise)) / lsb); /* half to even, as round() */
    a->completed = n;
    a->code = (int32_t)(code < -32768 ? -32768 : (code > 32767 ? 32767 : code));
  }
  return a->code;
}

int hal_read(double *v1, double *v2) {
  const double lsb = 6.144 / 32768.0;
  if (sim.frame_pending) { /* the simulated host's frame, stamped with the cycle's start (PiLink.poll) */
    atomic_store(&sim.S->link_frame_ns, sim.virt ? sim.vt : rt_now_ns());
    sim.frame_pending = 0;
  }
  if (sim.i2c_fail) {
    if (sim.i2c_fail_left > 0 && --sim.i2c_fail_left == 0) sim.i2c_fail = 0;
    errno = EREMOTEIO;
    return -1;
  }
  *v1 = ads_read(&sim.ads[0], 0) * lsb;
  *v2 = ads_read(&sim.ads[1], 1) * lsb;
  return 0;
}

void hal_set_dir(int in1, int in2) {
  sim.in1 = in1 != 0;
  sim.in2 = in2 != 0;
  pins_changed();
}

void hal_set_duty(double duty_pct) {
  sim.duty = duty_pct;
  pins_changed();
}

void hal_coast_now(void) {
  sim.duty = 0.0;
  sim.in1 = sim.in2 = 0;
  if (sim.S != NULL) rt_sim_coast_pins(sim.S);
}

void hal_after_cycle(rt_loop *L, int64_t k) {
  const rt_config *c = &sim.S->cfg;
  int i;
  for (i = 0; i < c->n_inject && i < RT_NINJECT; ++i) {
    const rt_inject *j = &c->inject[i];
    if (j->cycle == k + 1 && j->kind == RT_INJ_LINK_SILENT) sim.link_silent = 1; /* no frame for cycle k+1 on */
  }
  if (sim.link_sim && !sim.link_silent) sim.frame_pending = 1;
  for (i = 0; i < c->n_inject && i < RT_NINJECT; ++i) {
    const rt_inject *j = &c->inject[i];
    if (j->cycle != k) continue;
    switch (j->kind) {
      case RT_INJ_SENSOR_VOLTS:
        sim.override_on[j->arg & 1] = 1;
        sim.override_v[j->arg & 1] = j->value;
        break;
      case RT_INJ_SENSOR_OFFSET: {
        int s = j->arg & 1;
        double th = sync_plant() + j->value;
        sim.override_v[s] = sim.pot[2 * s] + sim.pot[2 * s + 1] * th;
        sim.override_on[s] = 1;
        break;
      }
      case RT_INJ_STUCK:
        sync_plant();
        sim.stuck = 1;
        break;
      case RT_INJ_I2C_FAIL:
        sim.i2c_fail = 1;
        sim.i2c_fail_left = j->arg;
        break;
      case RT_INJ_SENSOR_RESTORE: sim.override_on[0] = sim.override_on[1] = 0; sim.drift_on = 0; break;
      case RT_INJ_SENSOR_DRIFT:
        sim.drift_on = 1;
        sim.drift_sensor = j->arg & 1;
        sim.drift_rate = j->value;
        sim.drift_t0 = (double)(k + 1) * c->period_s;
        break;
      case RT_INJ_CLOCK_JUMP: sim.vt += (uint64_t)llround(j->value * 1e9); break;
      case RT_INJ_NAN_OUTPUT:
      case RT_INJ_CTRL_ERROR: rt_force(L, j->kind); break;
      case RT_INJ_REFERENCE: rt_force_reference(L, j->value); break;
      case RT_INJ_CLEAR: rt_push_cmd(sim.S, RT_CMD_CLEAR, 0, 0.0); break;
      case RT_INJ_PARAM_PUBLISH: rt_publish_params(sim.S); break;
      case RT_INJ_LINK_RESUME: sim.link_silent = 0; sim.frame_pending = 1; break;
      default: break;
    }
  }
  if (sim.drift_on) { /* the drifting sensor for the next cycle's read */
    int s = sim.drift_sensor;
    double th = sync_plant() + sim.drift_rate * ((double)(k + 1) * c->period_s - sim.drift_t0);
    sim.override_v[s] = sim.pot[2 * s] + sim.pot[2 * s + 1] * th;
    sim.override_on[s] = 1;
  }
}

/* The plant angle [rad] (tests). */
double sim_theta(void) { return sim.theta; }

void hal_close(void) { hal_coast_now(); }

/* Tests: n numbers of random.Random(seed).gauss(0, 1). */
void sim_gauss(uint32_t seed, int n, double *out) {
  mt_t m;
  int i;
  mt_seed(&m, seed);
  for (i = 0; i < n; ++i) out[i] = mt_gauss(&m, 1.0);
}

/* The supervisor's coast when the loop has stopped (simulated back-end: the pins in the block). */
int hal_emergency_coast(rt_shm *S, const hal_options *o) {
  (void)o;
  rt_sim_coast_pins(S);
  return 0;
}
