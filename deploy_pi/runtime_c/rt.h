/* The C runtime of the 500 Hz throttle loop: the shared-memory block between the loop and its
 * Python supervisor (deploy_pi/supervisor.py), and the loop's core.
 *
 * One process (the loop, main.c) and one supervisor share one file-backed mapping (rt_shm):
 *   - the configuration (written by the supervisor before the loop starts, read-only after);
 *   - heartbeats both ways (CLOCK_MONOTONIC ns), the loop's status and its first fault reports;
 *   - two lock-free single-producer/single-consumer rings: log samples (loop -> supervisor) and
 *     commands (supervisor -> loop); head and tail are C11 atomics, written by one side each;
 *   - a double-buffered parameter block: the supervisor writes the inactive set and publishes it
 *     by bumping param_seq; the loop swaps at the start of a cycle (bumpless set_params) and
 *     acknowledges with param_applied; the supervisor writes again only after the acknowledgement.
 * Units are SI (rad, s, V) and % duty, as in the Python package.
 */
#ifndef THR_RT_H
#define THR_RT_H

#include <stdatomic.h>
#include <stdint.h>

#define RT_MAGIC 0x31545254u /* "TRT1" */
#define RT_VERSION 1u
#define RT_LOG_N 8192u       /* power of two */
#define RT_CMD_N 256u        /* power of two */
#define RT_PARAM_N 1024
#define RT_REF_N 64
#define RT_NFAULT 16
#define RT_NINJECT 16

/* Fault bits: the same codes as deploy_pi/safety.py's Fault; SUPERVISOR is the C loop's own
 * (the supervisor's heartbeat stopped). */
enum {
  RT_F_SENSOR1_RANGE = 1 << 0,
  RT_F_SENSOR2_RANGE = 1 << 1,
  RT_F_SENSOR_DISAGREE = 1 << 2,
  RT_F_TRACKING = 1 << 3,
  RT_F_STUCK = 1 << 4,
  RT_F_OUTPUT = 1 << 5,
  RT_F_OVERRUN = 1 << 6,
  RT_F_LINK = 1 << 7,
  RT_F_ADC = 1 << 8,
  RT_F_INTERNAL = 1 << 9, /* the Python loop's "any other exception"; the C loop has no exceptions */
  RT_F_RETURN = 1 << 10,  /* the limp-home return check failed (run by the supervisor before start) */
  RT_F_SENSOR_DRIFT = 1 << 11,
  RT_F_SUPERVISOR = 1 << 15
};

/* Controllers (the binary is built for one; the shared block says which one is expected). */
enum { RT_CTRL_PID = 1, RT_CTRL_OSQP = 2, RT_CTRL_DAQP = 3, RT_CTRL_EMPC = 4 };

/* Commands (supervisor -> loop). */
enum {
  RT_CMD_REF = 1,   /* value: reference [rad] (replaces the built-in schedule) */
  RT_CMD_CLEAR = 2, /* clear the latched faults and re-arm (bumpless restart at the current angle) */
  RT_CMD_STOP = 3,  /* disarm (coast) */
  RT_CMD_QUIT = 4,  /* end the loop (coast, exit 0) */
  RT_CMD_REF_SCHEDULE = 5 /* back to the built-in reference schedule */
};

/* Status bits. */
enum {
  RT_ST_RUNNING = 1,
  RT_ST_ARMED = 2,
  RT_ST_COASTING = 4,
  RT_ST_EXITED = 8,
  RT_ST_SUP_LOST = 16,
  RT_ST_MISS = 32
};

/* Fault injection on the simulated back-end (tests): applied after cycle `cycle`. */
enum {
  RT_INJ_SENSOR_VOLTS = 1, /* arg: sensor 0/1, value: fixed voltage [V] */
  RT_INJ_SENSOR_OFFSET = 2, /* arg: sensor 0/1, value: angle offset [rad] at this moment, then held */
  RT_INJ_STUCK = 3,        /* the plate sticks where it is */
  RT_INJ_I2C_FAIL = 4,     /* the next arg reads fail (EREMOTEIO); arg 0: every read from now */
  RT_INJ_CLOCK_JUMP = 5,   /* virtual time jumps by value [s] (the cycle's work "took" that long) */
  RT_INJ_NAN_OUTPUT = 6,   /* the controller returns NaN from the next cycle */
  RT_INJ_CTRL_ERROR = 7,   /* the controller fails (error code) from the next cycle */
  RT_INJ_REFERENCE = 8,    /* the built-in reference becomes value [rad] */
  RT_INJ_LINK_SILENT = 9,  /* a host link is simulated: a frame every cycle, none from this cycle on */
  RT_INJ_CLEAR = 10,       /* a CLEAR command arrives (as from the supervisor) */
  RT_INJ_LINK_RESUME = 11, /* the simulated host sends frames again */
  RT_INJ_SENSOR_RESTORE = 12, /* both sensors read the plate again */
  RT_INJ_SENSOR_DRIFT = 13,   /* arg: sensor 0/1 reads the plate plus value [rad/s] * time since now */
  RT_INJ_PARAM_PUBLISH = 14   /* publish the staged parameter set (swapped in at the next cycle) */
};

typedef struct {
  double t, u, theta, r, late_s, compute_s;
  uint32_t fault, flags;
} rt_sample;

typedef struct {
  uint32_t type, arg;
  double value;
} rt_cmd;

typedef struct {
  int64_t cycle;
  double t, value;
} rt_report;

typedef struct {
  int64_t cycle;
  int32_t kind, arg;
  double value;
} rt_inject;

/* The run's configuration: doubles, then int32s, then int64 (mirrored by ctypes in Python). */
typedef struct {
  double period_s;
  /* the safety monitor (deploy_pi.safety.SafetySettings); link/supervisor timeouts <= 0: none */
  double v_min_V, v_max_V, disagree_rad, drift_rad, drift_time_s, track_error_rad, track_time_s, stuck_u_pct, stuck_error_rad,
      stuck_move_rad, stuck_time_s, stop_margin_rad, overrun_s, link_timeout_s, sup_timeout_s;
  double cal[4]; /* offset1 [V], gain1 [V/rad], offset2, gain2 */
  double theta_min, theta_max, theta_lh; /* end stops and limp-home [rad] */
  double ref_period_s; /* the schedule repeats with this period [s] (<= 0: holds its last value) */
  /* the setpoint limit per period [rad] (<= 0: none, the reference as it comes and no target):
     r_k = r_{k-1} + clip(alpha_k - r_{k-1}, +-ref_step_rad), deploy_pi/reference.py */
  double ref_step_rad;
  double ref_t[RT_REF_N], ref_r[RT_REF_N]; /* built-in reference: r = ref_r[i] from ref_t[i] [s] */
  /* simulated back-end: the plant, the potentiometers, the start angle, substep, seed */
  double sim_params[12], sim_pot[4], sim_theta0, sim_substep;
  int32_t debounce, n_ref, controller, armed, realtime_priority, cpu, lock_memory, sim_seed, sim_virtual,
      n_inject, latched0 /* faults latched from the start (RETURN from the supervisor's check) */, pad0;
  int64_t n_cycles; /* 0: until stopped */
  rt_inject inject[RT_NINJECT];
} rt_config;

typedef struct {
  uint32_t magic, version, size, n_params;
  rt_config cfg;
  _Atomic uint64_t loop_beat_ns, sup_beat_ns, link_frame_ns; /* link_frame_ns 0: no link supervision */
  _Atomic uint32_t state, fault;
  _Atomic int64_t cycle, misses, skipped, cycles_run;
  double u, theta, r;
  _Atomic int64_t refused, adc_retries; /* references refused (outside the travel), reads retried */
  int32_t exit_code, first_coast_valid;
  int64_t first_coast_cycle;
  rt_report reports[RT_NFAULT];
  /* the bridge pins as the simulated back-end drives them (and the supervisor coasts them) */
  _Atomic int32_t pin_in1, pin_in2;
  _Atomic int64_t duty_micro; /* duty [1e-6 %] */
  _Atomic uint64_t log_head, log_tail;
  rt_sample log[RT_LOG_N];
  _Atomic uint64_t cmd_head, cmd_tail;
  rt_cmd cmd[RT_CMD_N];
  _Atomic uint32_t param_seq, param_applied, param_active, param_swaps;
  int64_t param_swap_cycle;
  double params[2][RT_PARAM_N];
} rt_shm;

/* ---- the core (rt_core.c) ---- */
typedef struct rt_loop rt_loop;

const char *rt_version(void);
uint64_t rt_now_ns(void);
/* Sizes for the Python mirror to check against. */
int64_t rt_sizeof(int what);

/* Supervisor helpers (lock-free, one producer and one consumer per ring). */
int rt_shm_init(rt_shm *S, const rt_config *cfg, const double *params0, int n);
int rt_push_cmd(rt_shm *S, uint32_t type, uint32_t arg, double value);
int rt_pop_log(rt_shm *S, rt_sample *out, int max);
int rt_offer_params(rt_shm *S, const double *p, int n); /* 0 published, 1 busy (swap pending) */
void rt_sup_beat(rt_shm *S);
void rt_link_frame(rt_shm *S, uint64_t now_ns);
int rt_stage_params(rt_shm *S, const double *p, int n);
void rt_publish_params(rt_shm *S);
void rt_sim_coast_pins(rt_shm *S);

/* The loop's core: one cycle given the sensors; the caller drives the bridge and the clock. */
rt_loop *rt_loop_new(rt_shm *S);
void rt_loop_free(rt_loop *L);
enum { RT_ACT_NONE = 0, RT_ACT_APPLY = 1, RT_ACT_COAST = 2 };
/* Returns RT_ACT_APPLY (apply *u [%]), RT_ACT_COAST (coast now) or RT_ACT_NONE (stay coasted).  adc_ok 0: the I2C read failed.
 * lateness_s: how far this start, or the previous end, was past its deadline.
 * now_ns: the HAL's clock, for the link's age (the supervisor's heartbeat uses CLOCK_MONOTONIC). */
int rt_loop_start(rt_loop *L, double v1, double v2, int adc_ok);
int rt_cycle(rt_loop *L, int64_t k, double v1, double v2, int adc_ok, double lateness_s, uint64_t now_ns,
             double *u);
int rt_loop_quit(const rt_loop *L);
void rt_force(rt_loop *L, int kind); /* tests: RT_INJ_NAN_OUTPUT / RT_INJ_CTRL_ERROR / RT_INJ_REFERENCE */
void rt_force_reference(rt_loop *L, double r);
void rt_log(rt_loop *L, int64_t k, double late_s, double compute_s);
int rt_replay(rt_shm *S, const double *v1, const double *v2, const int *adc_ok, int n, double *u, int *drive);
int rt_status(rt_shm *S, double *out, int n);
int64_t rt_fault_report(rt_shm *S, int bit, double *t, double *value);
uint64_t rt_loop_beat(rt_shm *S);

/* The bridge: break-before-make on the HAL's pins (hbridge.py's HBridge). */
void bridge_start(void);
void bridge_apply(double u);
void bridge_coast(void);
int bridge_coasting(void);

#endif
