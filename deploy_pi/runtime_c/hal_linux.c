/* The Raspberry Pi back-end.
 *
 *  - I2C: /dev/i2c-1 through i2c-dev.  Both ADS1115 (0x48, 0x49) are configured once (continuous,
 *    +-6.144 V, 860 SPS, comparator off) and their pointer left on the conversion register, so a
 *    cycle is ONE I2C_RDWR ioctl with two 2-byte read messages (repeated start between them).
 *  - PWM: the kernel PWM on GPIO18 (dtoverlay=pwm,pin=18,func=2) through sysfs
 *    /sys/class/pwm/pwmchipN/pwmM: period, duty_cycle (kept open: one pwrite per change), enable.
 *  - GPIO17/27: the GPIO character device, uAPI v2 (GPIO_V2_GET_LINE_IOCTL, one request for both
 *    lines as outputs starting low; GPIO_V2_LINE_SET_VALUES_IOCTL), no library (libgpiod's v1 and
 *    v2 APIs differ between Debian releases; the kernel uAPI v2 is in every kernel since 5.10).
 *  - time: CLOCK_MONOTONIC with clock_nanosleep(TIMER_ABSTIME).
 *
 * hal_coast_now uses only write(2)/ioctl(2) on descriptors opened in advance: async-signal-safe.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <linux/gpio.h>
#include <linux/i2c-dev.h>
#include <linux/i2c.h>
#include <stdio.h>
#include <string.h>
#include <sys/ioctl.h>
#include <time.h>
#include <unistd.h>

#include "hal.h"
#include "rt.h"

static struct {
  int i2c_fd, line_fd, duty_fd;
  int addr1, addr2;
  long period_ns;
  char pwm_dir[128];
  char err[320];
} hw = {-1, -1, -1, 0x48, 0x49, 50000, "", ""};

const char *hal_error(void) { return hw.err; }

uint64_t hal_now_ns(void) { return rt_now_ns(); }

void hal_sleep_until_ns(uint64_t t_ns) {
  struct timespec ts;
  ts.tv_sec = (time_t)(t_ns / 1000000000ull);
  ts.tv_nsec = (long)(t_ns % 1000000000ull);
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
  }
}

static int write_file(const char *dir, const char *name, long value) {
  char path[192], buf[32];
  int fd, n, ok;
  snprintf(path, sizeof path, "%s/%s", dir, name);
  fd = open(path, O_WRONLY | O_CLOEXEC);
  if (fd < 0) return -1;
  n = snprintf(buf, sizeof buf, "%ld\n", value);
  ok = write(fd, buf, (size_t)n) == n;
  close(fd);
  return ok ? 0 : -1;
}

static int rate_bits(int rate) {
  static const int rates[8] = {8, 16, 32, 64, 128, 250, 475, 860};
  int i;
  for (i = 0; i < 8; ++i)
    if (rates[i] == rate) return i;
  return -1;
}

static int ads_configure(int addr, int rate) {
  /* MUX 100 (AIN0 single-ended), PGA 000 (+-6.144 V), MODE 0 (continuous), DR, COMP_QUE 11 */
  int dr = rate_bits(rate);
  unsigned w;
  uint8_t cfg[3], ptr = 0x00;
  struct i2c_msg m[2];
  struct i2c_rdwr_ioctl_data d;
  if (dr < 0) return -1;
  w = (0x4u << 12) | (0u << 9) | ((unsigned)dr << 5) | 0x3u;
  cfg[0] = 0x01;
  cfg[1] = (uint8_t)(w >> 8);
  cfg[2] = (uint8_t)(w & 0xFF);
  m[0].addr = (uint16_t)addr;
  m[0].flags = 0;
  m[0].len = 3;
  m[0].buf = cfg;
  m[1].addr = (uint16_t)addr;
  m[1].flags = 0;
  m[1].len = 1;
  m[1].buf = &ptr; /* leave the pointer on the conversion register */
  d.msgs = m;
  d.nmsgs = 2;
  return ioctl(hw.i2c_fd, I2C_RDWR, &d) < 0 ? -1 : 0;
}

int hal_open(rt_shm *S, const hal_options *o) {
  struct gpio_v2_line_request req;
  char chip[64];
  (void)S;
  hw.addr1 = o->addr1;
  hw.addr2 = o->addr2;
  hw.i2c_fd = open(o->i2c_dev, O_RDWR | O_CLOEXEC);
  if (hw.i2c_fd < 0) {
    snprintf(hw.err, sizeof hw.err, "cannot open %s (%s): enable I2C (dtparam=i2c_arm=on) and add the user to the i2c group",
             o->i2c_dev, strerror(errno));
    return -1;
  }
  if (ads_configure(hw.addr1, o->rate_sps) || ads_configure(hw.addr2, o->rate_sps)) {
    snprintf(hw.err, sizeof hw.err, "the ADS1115 at 0x%02X/0x%02X did not answer on %s (%s): check wiring and ADDR pins",
             hw.addr1, hw.addr2, o->i2c_dev, strerror(errno));
    return -1;
  }
  /* direction lines, both low from the first moment */
  {
    int chip_fd = open(o->gpiochip, O_RDWR | O_CLOEXEC);
    if (chip_fd < 0) {
      snprintf(hw.err, sizeof hw.err, "cannot open %s (%s): add the user to the gpio group", o->gpiochip, strerror(errno));
      return -1;
    }
    memset(&req, 0, sizeof req);
    req.offsets[0] = (uint32_t)o->in1;
    req.offsets[1] = (uint32_t)o->in2;
    req.num_lines = 2;
    snprintf(req.consumer, sizeof req.consumer, "throttle-rt");
    req.config.flags = GPIO_V2_LINE_FLAG_OUTPUT;
    req.config.num_attrs = 1;
    req.config.attrs[0].attr.id = GPIO_V2_LINE_ATTR_ID_OUTPUT_VALUES;
    req.config.attrs[0].attr.values = 0;
    req.config.attrs[0].mask = 3;
    if (ioctl(chip_fd, GPIO_V2_GET_LINE_IOCTL, &req) < 0) {
      snprintf(hw.err, sizeof hw.err, "cannot request GPIO%d/GPIO%d on %s (%s): in use by another program?", o->in1,
               o->in2, o->gpiochip, strerror(errno));
      close(chip_fd);
      return -1;
    }
    close(chip_fd);
    hw.line_fd = req.fd;
  }
  /* the kernel PWM */
  snprintf(chip, sizeof chip, "/sys/class/pwm/pwmchip%d", o->pwmchip);
  snprintf(hw.pwm_dir, sizeof hw.pwm_dir, "%s/pwm%d", chip, o->pwm_channel);
  if (access(hw.pwm_dir, F_OK) != 0 && write_file(chip, "export", o->pwm_channel) != 0) {
    snprintf(hw.err, sizeof hw.err, "cannot export PWM %d on %s (%s): add dtoverlay=pwm,pin=18,func=2 to /boot/config.txt",
             o->pwm_channel, chip, strerror(errno));
    return -1;
  }
  hw.period_ns = (long)(1e9 / o->pwm_hz + 0.5);
  {
    int tries;
    for (tries = 0; tries < 50 && write_file(hw.pwm_dir, "duty_cycle", 0) != 0; ++tries) usleep(10000); /* udev */
  }
  if (write_file(hw.pwm_dir, "period", hw.period_ns) || write_file(hw.pwm_dir, "duty_cycle", 0) ||
      write_file(hw.pwm_dir, "enable", 1)) {
    snprintf(hw.err, sizeof hw.err, "cannot set up %s (%s)", hw.pwm_dir, strerror(errno));
    return -1;
  }
  {
    char path[192];
    snprintf(path, sizeof path, "%s/duty_cycle", hw.pwm_dir);
    hw.duty_fd = open(path, O_WRONLY | O_CLOEXEC);
    if (hw.duty_fd < 0) {
      snprintf(hw.err, sizeof hw.err, "cannot open %s (%s)", path, strerror(errno));
      return -1;
    }
  }
  return 0;
}

int hal_read(double *v1, double *v2) {
  uint8_t b1[2], b2[2];
  struct i2c_msg m[2];
  struct i2c_rdwr_ioctl_data d;
  const double lsb = 6.144 / 32768.0;
  m[0].addr = (uint16_t)hw.addr1;
  m[0].flags = I2C_M_RD;
  m[0].len = 2;
  m[0].buf = b1;
  m[1].addr = (uint16_t)hw.addr2;
  m[1].flags = I2C_M_RD;
  m[1].len = 2;
  m[1].buf = b2;
  d.msgs = m;
  d.nmsgs = 2;
  if (ioctl(hw.i2c_fd, I2C_RDWR, &d) != 2) return -1;
  *v1 = (int16_t)((uint16_t)(b1[0] << 8) | b1[1]) * lsb;
  *v2 = (int16_t)((uint16_t)(b2[0] << 8) | b2[1]) * lsb;
  return 0;
}

static void set_lines(int in1, int in2) {
  struct gpio_v2_line_values v;
  if (hw.line_fd < 0) return;
  v.mask = 3;
  v.bits = (uint64_t)(in1 ? 1 : 0) | (uint64_t)(in2 ? 2 : 0);
  (void)ioctl(hw.line_fd, GPIO_V2_LINE_SET_VALUES_IOCTL, &v);
}

static void write_duty_ns(long ns) {
  char buf[24];
  int n = 0, i;
  char tmp[24];
  if (hw.duty_fd < 0) return;
  /* itoa by hand: snprintf is not async-signal-safe */
  if (ns <= 0) tmp[n++] = '0';
  while (ns > 0 && n < 20) {
    tmp[n++] = (char)('0' + ns % 10);
    ns /= 10;
  }
  for (i = 0; i < n; ++i) buf[i] = tmp[n - 1 - i];
  buf[n++] = '\n';
  (void)pwrite(hw.duty_fd, buf, (size_t)n, 0);
}

void hal_set_dir(int in1, int in2) { set_lines(in1, in2); }

void hal_set_duty(double duty_pct) {
  if (duty_pct < 0) duty_pct = 0;
  if (duty_pct > 100) duty_pct = 100;
  write_duty_ns((long)(hw.period_ns * duty_pct / 100.0));
}

void hal_coast_now(void) {
  write_duty_ns(0);
  set_lines(0, 0);
}

void hal_after_cycle(rt_loop *L, int64_t k) {
  (void)L;
  (void)k;
}

void hal_close(void) {
  hal_coast_now();
  if (hw.duty_fd >= 0) {
    close(hw.duty_fd);
    hw.duty_fd = -1;
    (void)write_file(hw.pwm_dir, "enable", 0);
  }
  if (hw.line_fd >= 0) { /* released low: with the pull-downs on IN1/IN2 they stay low */
    close(hw.line_fd);
    hw.line_fd = -1;
  }
  if (hw.i2c_fd >= 0) {
    close(hw.i2c_fd);
    hw.i2c_fd = -1;
  }
}

/* The supervisor's coast when the loop has stopped (SIGKILL, OOM killer, a hang): the dead loop's
 * line request was released with its descriptors, so the supervisor requests GPIO17/27 itself,
 * as outputs driven low, and keeps them; the kernel PWM keeps its last duty when its user dies
 * (its sysfs state belongs to the kernel), so duty 0 and enable 0 are written.  A hung loop still
 * holds its request: the request fails with EBUSY and only the PWM is stopped (the bridge then
 * sees no PWM, which coasts the motor just the same).  Returns 0 when both parts succeeded. */
int hal_emergency_coast(rt_shm *S, const hal_options *o) {
  static int held_fd = -1;
  char dir[96], chip[64];
  int rc = 0;
  (void)S;
  snprintf(chip, sizeof chip, "/sys/class/pwm/pwmchip%d", o->pwmchip);
  snprintf(dir, sizeof dir, "%s/pwm%d", chip, o->pwm_channel);
  if (write_file(dir, "duty_cycle", 0) != 0 || write_file(dir, "enable", 0) != 0) rc = -1;
  if (held_fd < 0) {
    struct gpio_v2_line_request req;
    int chip_fd = open(o->gpiochip, O_RDWR | O_CLOEXEC);
    if (chip_fd < 0) return -1;
    memset(&req, 0, sizeof req);
    req.offsets[0] = (uint32_t)o->in1;
    req.offsets[1] = (uint32_t)o->in2;
    req.num_lines = 2;
    snprintf(req.consumer, sizeof req.consumer, "throttle-supervisor");
    req.config.flags = GPIO_V2_LINE_FLAG_OUTPUT;
    req.config.num_attrs = 1;
    req.config.attrs[0].attr.id = GPIO_V2_LINE_ATTR_ID_OUTPUT_VALUES;
    req.config.attrs[0].attr.values = 0;
    req.config.attrs[0].mask = 3;
    if (ioctl(chip_fd, GPIO_V2_GET_LINE_IOCTL, &req) < 0)
      rc = -1;
    else
      held_fd = req.fd;
    close(chip_fd);
  }
  return rc;
}
