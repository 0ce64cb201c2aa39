/* The hardware options both back-ends start from (hal.h): the Raspberry Pi wiring of the spec's
 * rig.  One definition, linked with either hal_linux.c or hal_sim.c (the simulated back-end takes
 * the same options, so a program's command line means the same on both). */
#include "hal.h"

void hal_default_options(hal_options *o) {
  o->i2c_dev = "/dev/i2c-1";
  o->gpiochip = "/dev/gpiochip0";
  o->pwmchip = 0;
  o->pwm_channel = 0;
  o->pwm_hz = 20000.0;
  o->addr1 = 0x48;
  o->addr2 = 0x49;
  o->rate_sps = 860;
  o->in1 = 17;
  o->in2 = 27;
}
