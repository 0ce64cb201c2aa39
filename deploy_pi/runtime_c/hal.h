/* The hardware-abstraction seam of the C loop: two back-ends behind one set of calls.
 *
 *   hal_sim.c   - the exact plant (mpc_throttle.model.plant_py in C), two ADS1115 returning codes
 *                 quantised like deploy_pi/sim.py (same noise stream, same LSB and clipping), the
 *                 H-bridge pins; real or virtual time.
 *   hal_linux.c - i2c-dev (one I2C_RDWR of both conversion registers), the kernel PWM on GPIO18
 *                 (sysfs pwmchip), GPIO17/27 through the GPIO character device (uAPI v2 ioctls).
 *
 * Times are CLOCK_MONOTONIC ns.  Everything called from a signal handler is marked so.
 */
#ifndef THR_HAL_H
#define THR_HAL_H

#include <stdint.h>

#include "rt.h"

typedef struct {
  const char *i2c_dev;   /* "/dev/i2c-1" */
  const char *gpiochip;  /* "/dev/gpiochip0" */
  int pwmchip, pwm_channel;
  double pwm_hz;         /* 20 kHz */
  int addr1, addr2;      /* 0x48, 0x49 */
  int rate_sps;          /* 860 */
  int in1, in2;          /* BCM 17, 27 */
} hal_options;

void hal_default_options(hal_options *o);
/* Open and configure the hardware; 0 ok, else -1 with a message in hal_error(). */
int hal_open(rt_shm *S, const hal_options *o);
const char *hal_error(void);
/* Both sensor voltages [V]; 0 ok, -1 when the I2C transfer failed. */
int hal_read(double *v1, double *v2);
/* The bridge: direction lines and PWM duty [0, 100] %. */
void hal_set_dir(int in1, int in2);
void hal_set_duty(double duty_pct);
/* Duty 0 and both direction lines low, with async-signal-safe calls only (signal handlers). */
void hal_coast_now(void);
uint64_t hal_now_ns(void);
void hal_sleep_until_ns(uint64_t t_ns);
/* Simulated back-end: apply the fault injections scheduled after cycle k; no-op on hardware. */
void hal_after_cycle(rt_loop *L, int64_t k);
void hal_close(void);
/* From the supervisor's process: coast a bridge whose loop has died (see hal_linux.c). */
int hal_emergency_coast(rt_shm *S, const hal_options *o);

#endif
