/* The loop's core, shared by the program (main.c) and the test library: one cycle of
 * deploy_pi/loop.py's ControlLoop.run, the rings, the parameter swap, the bridge sequencing. */
#define _GNU_SOURCE
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "ctrl.h"
#include "hal.h"
#include "rt.h"
#include "safety.h"

struct rt_loop {
  rt_shm *S;
  const rt_config *c;
  safety_t safety;
  double ps[RT_PARAM_N]; /* the parameter set in use (a private copy) */
  int64_t arm_cycle;
  int armed, arm_pending, coasting, quit, have_ref_cmd, sup_lost, initialised, have_r_last, have_r_s;
  double ref_cmd, ref_forced, r_last, u_good;
  double r_s, r0_arm; /* the setpoint limit's state (the last shaped reference), the armed law's r0 [rad] */
  int ref_forced_on, force_nan, force_error;
  uint32_t fault_sent;
};

const char *rt_version(void) { return "throttle-rt 1"; }

uint64_t rt_now_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

int64_t rt_sizeof(int what) {
  switch (what) {
    case 0: return (int64_t)sizeof(rt_shm);
    case 1: return (int64_t)sizeof(rt_config);
    case 2: return (int64_t)sizeof(rt_sample);
    case 3: return (int64_t)sizeof(rt_inject);
    case 4: return RT_PARAM_N;
    case 5: return RT_LOG_N;
    case 6: return ctrl_kind();
    case 7: return ctrl_n_params();
    case 8: return (int64_t)sizeof(rt_report);
    default: return -1;
  }
}

/* ------------------------------------------------------------------ supervisor side */
int rt_shm_init(rt_shm *S, const rt_config *cfg, const double *params0, int n) {
  if (n < 0 || n > RT_PARAM_N) return -1;
  memset(S, 0, sizeof *S);
  S->cfg = *cfg;
  memcpy(S->params[0], params0, sizeof(double) * (size_t)n);
  S->n_params = (uint32_t)n;
  S->size = (uint32_t)sizeof *S;
  S->version = RT_VERSION;
  S->param_swap_cycle = -1;
  atomic_store(&S->sup_beat_ns, rt_now_ns());
  atomic_store_explicit(&S->magic, RT_MAGIC, memory_order_release);
  return 0;
}

int rt_push_cmd(rt_shm *S, uint32_t type, uint32_t arg, double value) {
  uint64_t head = atomic_load_explicit(&S->cmd_head, memory_order_relaxed);
  uint64_t tail = atomic_load_explicit(&S->cmd_tail, memory_order_acquire);
  rt_cmd *c;
  if (head - tail >= RT_CMD_N) return -1; /* full */
  c = &S->cmd[head & (RT_CMD_N - 1)];
  c->type = type;
  c->arg = arg;
  c->value = value;
  atomic_store_explicit(&S->cmd_head, head + 1, memory_order_release);
  return 0;
}

int rt_pop_log(rt_shm *S, rt_sample *out, int max) {
  uint64_t tail = atomic_load_explicit(&S->log_tail, memory_order_relaxed);
  uint64_t head = atomic_load_explicit(&S->log_head, memory_order_acquire);
  int n = 0;
  while (tail != head && n < max) out[n++] = S->log[tail++ & (RT_LOG_N - 1)];
  atomic_store_explicit(&S->log_tail, tail, memory_order_release);
  return n;
}

int rt_offer_params(rt_shm *S, const double *p, int n) {
  uint32_t seq = atomic_load_explicit(&S->param_seq, memory_order_relaxed);
  uint32_t active;
  if (n < 0 || n > RT_PARAM_N) return -1;
  if (atomic_load_explicit(&S->param_applied, memory_order_acquire) != seq) return 1; /* swap pending */
  active = atomic_load_explicit(&S->param_active, memory_order_acquire);
  memcpy(S->params[active ^ 1u], p, sizeof(double) * (size_t)n);
  atomic_store_explicit(&S->param_seq, seq + 1, memory_order_release);
  return 0;
}

/* Tests: write the inactive set without publishing it (RT_INJ_PARAM_PUBLISH publishes it). */
int rt_stage_params(rt_shm *S, const double *p, int n) {
  uint32_t active = atomic_load_explicit(&S->param_active, memory_order_acquire);
  if (n < 0 || n > RT_PARAM_N) return -1;
  memcpy(S->params[active ^ 1u], p, sizeof(double) * (size_t)n);
  return 0;
}

void rt_publish_params(rt_shm *S) { atomic_fetch_add_explicit(&S->param_seq, 1, memory_order_release); }

void rt_link_frame(rt_shm *S, uint64_t now_ns) { atomic_store_explicit(&S->link_frame_ns, now_ns, memory_order_release); }

void rt_sup_beat(rt_shm *S) { atomic_store_explicit(&S->sup_beat_ns, rt_now_ns(), memory_order_release); }

void rt_sim_coast_pins(rt_shm *S) {
  atomic_store(&S->duty_micro, 0);
  atomic_store(&S->pin_in1, 0);
  atomic_store(&S->pin_in2, 0);
}

/* ------------------------------------------------------------------ the bridge */
static int br_dir, br_started;
static double br_duty;

void bridge_start(void) {
  hal_set_dir(0, 0);
  hal_set_duty(0.0);
  br_dir = 0;
  br_duty = 0.0;
  br_started = 1;
}

void bridge_apply(double u) {
  int d;
  double duty;
  if (!isfinite(u)) {
    bridge_coast();
    return;
  }
  u = u < -100.0 ? -100.0 : (u > 100.0 ? 100.0 : u);
  d = u > 0.0 ? 1 : (u < 0.0 ? -1 : 0);
  if (d != br_dir) { /* break before make: duty 0, both low, then the new direction */
    if (br_duty != 0.0) {
      hal_set_duty(0.0);
      br_duty = 0.0;
    }
    if (br_dir != 0) hal_set_dir(0, 0);
    if (d != 0) hal_set_dir(d > 0, d < 0);
    br_dir = d;
  }
  duty = fabs(u);
  if (duty != br_duty) {
    hal_set_duty(duty);
    br_duty = duty;
  }
}

void bridge_coast(void) {
  hal_set_duty(0.0);
  hal_set_dir(0, 0);
  br_dir = 0;
  br_duty = 0.0;
}

int bridge_coasting(void) { return br_dir == 0; }

/* ------------------------------------------------------------------ the loop */
rt_loop *rt_loop_new(rt_shm *S) {
  rt_loop *L = calloc(1, sizeof *L);
  if (L == NULL) return NULL;
  L->S = S;
  L->c = &S->cfg;
  safety_init(&L->safety, L->c);
  memcpy(S->reports, L->safety.reports, sizeof S->reports);
  memcpy(L->ps, S->params[0], sizeof L->ps);
  atomic_store(&S->param_active, 0);
  L->armed = L->c->armed != 0;
  L->coasting = 1;
  L->r_last = NAN;
  if (L->c->latched0) safety_trip(&L->safety, (uint32_t)L->c->latched0, 0, 0.0, 0.0);
  return L;
}

void rt_loop_free(rt_loop *L) { free(L); }
int rt_loop_quit(const rt_loop *L) { return L->quit; }

void rt_force(rt_loop *L, int kind) {
  if (kind == RT_INJ_NAN_OUTPUT) L->force_nan = 1;
  if (kind == RT_INJ_CTRL_ERROR) L->force_error = 1;
}

void rt_force_reference(rt_loop *L, double r) {
  L->ref_forced = r;
  L->ref_forced_on = 1;
}

static double schedule(const rt_config *c, double t) {
  double r = c->ref_r[0];
  int i;
  if (c->ref_period_s > 0) t = fmod(t, c->ref_period_s);
  for (i = 1; i < c->n_ref && i < RT_REF_N; ++i)
    if (t >= c->ref_t[i]) r = c->ref_r[i];
  return r;
}

static int in_travel(const rt_config *c, double r) { return c->theta_min <= r && r <= c->theta_max; }

/* LoopReference.at (deploy_pi/reference.py): the target alpha_ref, 1 with *r set, or 0 (none). */
static int reference_at(rt_loop *L, double t, double *r) {
  const rt_config *c = L->c;
  double v;
  if (L->ref_forced_on) {
    v = L->ref_forced;
  } else if (L->have_ref_cmd) {
    *r = L->ref_cmd; /* range-checked when the command arrived */
    L->r_last = *r;
    L->have_r_last = 1;
    return 1;
  } else if (c->n_ref > 0) {
    v = schedule(c, t);
  } else {
    return 0;
  }
  if (!in_travel(c, v)) { /* refused and counted: the previous reference stays */
    atomic_fetch_add(&L->S->refused, 1);
    *r = L->r_last;
    return L->have_r_last;
  }
  L->r_last = v;
  L->have_r_last = 1;
  *r = v;
  return 1;
}

static void angles(const rt_config *c, double v1, double v2, double *a1, double *a2) {
  *a1 = (v1 - c->cal[0]) / c->cal[1];
  *a2 = (v2 - c->cal[2]) / c->cal[3];
}

/* The controller's fresh state at the current angle: a bumpless (re)start.  With the setpoint
   limit the reference restarts at the plate (r0 = y0); the limit's recursion continues from r0
   once the law runs (ControlLoop: LoopReference.restart). */
static int arm(rt_loop *L, double y, double r) {
  double y0 = isfinite(y) ? y : L->c->theta_lh;
  double r0 = (isfinite(r) && L->c->ref_step_rad <= 0) ? r : y0;
  if (ctrl_init(L->ps, y0, r0)) return -1;
  L->initialised = 1;
  L->r0_arm = r0;
  return 0;
}

/* LoopReference.shape: (r, target) for the law from the target alpha (has_a 0: none) and the
   angle y; 1 with both set, 0 no reference (the law holds the angle).  mpc_throttle.control.
   setpoint.shape_step_py's recursion: r + min(max(alpha - r, -step), step). */
static int shape(rt_loop *L, int has_a, double alpha, double y, int good, double *r, double *target) {
  double m = L->c->ref_step_rad, d;
  if (!has_a) {
    if (good) {
      L->r_s = y;
      L->have_r_s = 1;
    }
    return 0;
  }
  if (m <= 0) {
    *r = *target = alpha; /* target = r: no ramp ahead (the Python laws' target=None) */
    return 1;
  }
  if (!L->have_r_s) L->r_s = alpha;
  d = alpha - L->r_s;
  L->r_s += fmin(fmax(d, -m), m);
  L->have_r_s = 1;
  *r = L->r_s;
  *target = alpha;
  return 1;
}

static void handle_commands(rt_loop *L, int64_t k, double y) {
  rt_shm *S = L->S;
  uint64_t tail = atomic_load_explicit(&S->cmd_tail, memory_order_relaxed);
  uint64_t head = atomic_load_explicit(&S->cmd_head, memory_order_acquire);
  while (tail != head) {
    rt_cmd c = S->cmd[tail++ & (RT_CMD_N - 1)];
    switch (c.type) {
      case RT_CMD_REF:
        if (in_travel(L->c, c.value)) {
          L->ref_cmd = c.value;
          L->have_ref_cmd = 1;
        } else {
          atomic_fetch_add(&S->refused, 1);
        }
        break;
      case RT_CMD_REF_SCHEDULE: L->have_ref_cmd = 0; break;
      case RT_CMD_CLEAR: /* as ControlLoop._arm: disarmed now, armed with a fresh state next cycle */
        safety_clear(&L->safety);
        L->u_good = 0.0;
        L->armed = 0;
        L->arm_pending = L->safety.latched == 0 && arm(L, y, L->have_r_last ? L->r_last : y) == 0;
        L->arm_cycle = k + 1;
        break;
      case RT_CMD_STOP:
        L->armed = 0;
        L->arm_pending = 0;
        break;
      case RT_CMD_QUIT: L->quit = 1; break;
      default: break;
    }
  }
  atomic_store_explicit(&S->cmd_tail, tail, memory_order_release);
}

static void swap_params(rt_loop *L, int64_t k) {
  rt_shm *S = L->S;
  uint32_t seq = atomic_load_explicit(&S->param_seq, memory_order_acquire);
  uint32_t active;
  int rc;
  if (seq == atomic_load_explicit(&S->param_applied, memory_order_relaxed)) return;
  active = atomic_load_explicit(&S->param_active, memory_order_relaxed) ^ 1u;
  /* a set the law refuses (non-finite) leaves the old one in use, as the Python loop does; a law
     that lost its QP form on the way (-2) latches OUTPUT: nothing it computes reaches the motor */
  rc = L->initialised ? ctrl_set_params(S->params[active]) : 0;
  if (rc == 0) {
    memcpy(L->ps, S->params[active], sizeof L->ps);
    atomic_fetch_add(&S->param_swaps, 1);
    S->param_swap_cycle = k;
  } else if (rc < -1) {
    safety_trip(&L->safety, RT_F_OUTPUT, k, (double)k * L->c->period_s, NAN);
  }
  atomic_store_explicit(&S->param_active, active, memory_order_release);
  atomic_store_explicit(&S->param_applied, seq, memory_order_release);
}

/* The controller, built before the first deadline from one reading (as ControlLoop.run). */
int rt_loop_start(rt_loop *L, double v1, double v2, int adc_ok) {
  const rt_config *c = L->c;
  double a1, a2, y0, r0;
  angles(c, adc_ok ? v1 : NAN, adc_ok ? v2 : NAN, &a1, &a2);
  /* an implausible reading (no conversion yet: 0 V) is no start: the coasted plate rests at limp-home */
  y0 = adc_ok && safety_plausible(c, v1, v2, a1, a2) ? 0.5 * (a1 + a2) : NAN;
  if (!isfinite(y0)) y0 = c->theta_lh;
  r0 = c->n_ref > 0 ? schedule(c, 0.0) : y0;
  if (!in_travel(c, r0)) r0 = y0;
  if (arm(L, y0, r0)) {
    L->armed = 0;
    return -1;
  }
  L->r_s = L->r0_arm; /* the first cycle's limit starts where the law's state was built */
  L->have_r_s = 1;
  return 0;
}

int rt_cycle(rt_loop *L, int64_t k, double v1, double v2, int adc_ok, double lateness_s, uint64_t now_ns,
             double *u_out) {
  const rt_config *c = L->c;
  rt_shm *S = L->S;
  safety_t *sf = &L->safety;
  double t = (double)k * c->period_s, a1, a2, y, alpha = NAN, r = NAN, target = NAN, u = 0.0, link_age = -1.0;
  uint64_t link_ns;
  int good, ok, has_a, has_r, action;
  /* sense: a failed read (after the caller's one retry) latches ADC */
  if (!adc_ok) {
    safety_trip(sf, RT_F_ADC, k, t, 0.0);
    y = NAN;
    good = 0;
  } else {
    angles(c, v1, v2, &a1, &a2);
    y = 0.5 * (a1 + a2);
    good = safety_check_sensors(sf, k, t, v1, v2, a1, a2);
  }
  handle_commands(L, k, good ? y : NAN); /* a re-armed law never starts from a suspect angle */
  /* the target: the supervisor's, else the schedule (a sample outside the travel is refused
     and the previous one stays), else none (the law holds the angle; no tracking windows) */
  has_a = reference_at(L, t, &alpha);
  swap_params(L, k); /* a cycle boundary: before the law runs */
  if (L->arm_pending && k >= L->arm_cycle) {
    L->armed = 1;
    L->arm_pending = 0;
    L->r_s = L->r0_arm; /* the new state's reference: the limit continues from it */
    L->have_r_s = 1;
  }
  has_r = shape(L, has_a, alpha, y, good, &r, &target);
  if (!(L->armed && sf->latched == 0)) {
    u = 0.0;
  } else if (!good) {
    u = L->u_good; /* a suspect sample: the law never sees it, the last good duty is held */
  } else if (L->force_error || ctrl_step(has_r ? r : y, y, has_r ? target : y, &u) != 0) {
    u = NAN;
    safety_trip(sf, RT_F_OUTPUT, k, t, NAN);
  } else if (L->force_nan) {
    u = NAN;
  }
  /* the supervisor's heartbeat */
  if (c->sup_timeout_s > 0) {
    uint64_t beat = atomic_load_explicit(&S->sup_beat_ns, memory_order_acquire), wall = rt_now_ns();
    if (wall > beat && (double)(wall - beat) * 1e-9 > c->sup_timeout_s) {
      if (!L->sup_lost) safety_trip(sf, RT_F_SUPERVISOR, k, t, (double)(wall - beat) * 1e-9);
      L->sup_lost = 1;
    }
  }
  link_ns = atomic_load_explicit(&S->link_frame_ns, memory_order_acquire);
  if (link_ns != 0 && L->armed) link_age = now_ns > link_ns ? (double)(now_ns - link_ns) * 1e-9 : 0.0;
  ok = safety_check_output(sf, k, t, L->armed && has_r, r, y, u, lateness_s, link_age);
  /* actuate (ControlLoop._actuate) */
  if (ok && L->armed && (good || !L->coasting)) {
    action = RT_ACT_APPLY;
    L->coasting = 0;
    if (good) L->u_good = u;
  } else {
    action = RT_ACT_NONE;
    if (!L->coasting || k == 0) {
      action = RT_ACT_COAST;
      L->coasting = 1;
      if (!ok && !S->first_coast_valid) {
        S->first_coast_valid = 1;
        S->first_coast_cycle = k;
      }
    }
    if (!ok) L->u_good = 0.0;
    u = 0.0;
  }
  S->u = u;
  S->theta = y;
  S->r = has_r ? r : NAN;
  atomic_store(&S->fault, sf->latched);
  memcpy(S->reports, sf->reports, sizeof S->reports);
  *u_out = u;
  return action;
}

void rt_log(rt_loop *L, int64_t k, double late_s, double compute_s) {
  rt_shm *S = L->S;
  uint64_t head = atomic_load_explicit(&S->log_head, memory_order_relaxed);
  uint64_t tail = atomic_load_explicit(&S->log_tail, memory_order_acquire);
  uint32_t st = RT_ST_RUNNING | (L->armed ? RT_ST_ARMED : 0) | (L->coasting ? RT_ST_COASTING : 0) |
                (L->sup_lost ? RT_ST_SUP_LOST : 0);
  atomic_store(&S->state, st);
  atomic_store(&S->cycle, k);
  atomic_fetch_add(&S->cycles_run, 1);
  if (head - tail < RT_LOG_N) { /* full: the sample is dropped (the supervisor fell behind) */
    rt_sample *s = &S->log[head & (RT_LOG_N - 1)];
    s->t = (double)k * L->c->period_s;
    s->u = S->u;
    s->theta = S->theta;
    s->r = S->r;
    s->late_s = late_s;
    s->compute_s = compute_s;
    s->fault = L->safety.latched;
    s->flags = st;
    atomic_store_explicit(&S->log_head, head + 1, memory_order_release);
  }
}

/* Tests: the core on a recorded sensor sequence of n readings (no hardware, no clock): u[k] and
 * drive[k] for the n - 1 cycles. */
int rt_replay(rt_shm *S, const double *v1, const double *v2, const int *adc_ok, int n, double *u, int *drive) {
  rt_loop *L = rt_loop_new(S);
  int k;
  if (L == NULL) return -1;
  /* sample 0 is the reading before the first deadline; cycle k uses sample k + 1 */
  rt_loop_start(L, v1[0], v2[0], adc_ok == NULL ? 1 : adc_ok[0]);
  for (k = 0; k + 1 < n && !rt_loop_quit(L); ++k) {
    drive[k] = rt_cycle(L, k, v1[k + 1], v2[k + 1], adc_ok == NULL ? 1 : adc_ok[k + 1], 0.0, 0, &u[k]) == RT_ACT_APPLY;
  }
  rt_loop_free(L);
  return k;
}

/* The loop's status for the supervisor (doubles; see STATUS_FIELDS in __init__.py). */
int rt_status(rt_shm *S, double *out, int n) {
  double v[21];
  int i;
  v[0] = (double)atomic_load(&S->state);
  v[1] = (double)atomic_load(&S->fault);
  v[2] = (double)atomic_load(&S->cycle);
  v[3] = (double)atomic_load(&S->misses);
  v[4] = (double)atomic_load(&S->skipped);
  v[5] = S->u;
  v[6] = S->theta;
  v[7] = S->r;
  v[8] = S->first_coast_valid ? (double)S->first_coast_cycle : -1.0;
  v[9] = (double)atomic_load(&S->param_swaps);
  v[10] = (double)S->param_swap_cycle;
  v[11] = (double)atomic_load(&S->pin_in1);
  v[12] = (double)atomic_load(&S->pin_in2);
  v[13] = (double)atomic_load(&S->duty_micro) * 1e-6;
  v[14] = (double)atomic_load(&S->loop_beat_ns);
  v[15] = (double)S->exit_code;
  v[16] = (double)atomic_load(&S->param_seq);
  v[17] = (double)atomic_load(&S->param_applied);
  v[18] = (double)atomic_load(&S->refused);
  v[19] = (double)atomic_load(&S->adc_retries);
  v[20] = (double)atomic_load(&S->cycles_run);
  for (i = 0; i < n && i < 21; ++i) out[i] = v[i];
  return 21;
}

/* The first report of fault bit `bit` (0...15) in the run, also after a clear: cycle (-1: none),
 * time [s], value. */
int64_t rt_fault_report(rt_shm *S, int bit, double *t, double *value) {
  const rt_report *r;
  if (bit < 0 || bit >= RT_NFAULT) return -1;
  r = &S->reports[bit];
  *t = r->t;
  *value = r->value;
  return r->cycle;
}

uint64_t rt_loop_beat(rt_shm *S) { return atomic_load_explicit(&S->loop_beat_ns, memory_order_acquire); }
