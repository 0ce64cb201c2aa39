/* throttle-rt: the C loop as a program.  Usage:
 *
 *   throttle-rt SHM_FILE [--i2c /dev/i2c-1] [--gpiochip /dev/gpiochip0] [--pwmchip 0] [--pwm-hz 20000]
 *
 * SHM_FILE is the shared block the supervisor (deploy_pi/supervisor.py) created and initialised
 * (configuration, first parameter set).  Exit codes: 0 done, 2 bad arguments or shared block,
 * 3 hardware not available.  Every catchable way out coasts the bridge: the end of the loop,
 * SIGTERM/SIGINT/SIGHUP (the loop ends at the next cycle, then coasts), and the fatal signals
 * (SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT: coast from the handler with async-signal-safe calls,
 * then die of the signal).  SIGKILL cannot be caught: the supervisor's watchdog coasts then. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <sys/stat.h>
#include <unistd.h>

#include "ctrl.h"
#include "hal.h"
#include "rt.h"

int rt_run(rt_shm *S, const hal_options *o, volatile int *stop);
int rt_realtime(const rt_config *c, char *note, size_t n);

static volatile int stop_flag;

static void on_stop(int sig) {
  (void)sig;
  stop_flag = 1;
}

static void on_fatal(int sig) {
  hal_coast_now();
  signal(sig, SIG_DFL);
  raise(sig);
}

static void at_exit_coast(void) { hal_coast_now(); }

static int usage(const char *msg) {
  fprintf(stderr, "throttle-rt: %s\nusage: throttle-rt SHM_FILE [--i2c DEV] [--gpiochip DEV] [--pwmchip N] [--pwm-hz HZ]\n", msg);
  return 2;
}

int main(int argc, char **argv) {
  hal_options o;
  const char *path = NULL;
  int i, fd;
  rt_shm *S;
  struct sigaction sa;
  char note[160];
  static const int fatal[] = {SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT};
  hal_default_options(&o);
  for (i = 1; i < argc; ++i) {
    const char *a = argv[i];
    const char *v = i + 1 < argc ? argv[i + 1] : NULL;
    if (a[0] != '-') {
      if (path != NULL) return usage("one shared-block file only");
      path = a;
      continue;
    }
    if (v == NULL) return usage("option without a value");
    if (!strcmp(a, "--i2c"))
      o.i2c_dev = v;
    else if (!strcmp(a, "--gpiochip"))
      o.gpiochip = v;
    else if (!strcmp(a, "--pwmchip"))
      o.pwmchip = atoi(v);
    else if (!strcmp(a, "--pwm-hz"))
      o.pwm_hz = atof(v);
    else
      return usage("unknown option");
    ++i;
  }
  if (path == NULL) return usage("the shared-block file is missing");
  if (!(o.pwm_hz >= 10.0 && o.pwm_hz <= 1e6)) return usage("--pwm-hz must be 10 Hz ... 1 MHz");
  fd = open(path, O_RDWR | O_CLOEXEC);
  if (fd < 0) {
    fprintf(stderr, "throttle-rt: cannot open %s: %s\n", path, strerror(errno));
    return 2;
  }
  {
    struct stat st;
    if (fstat(fd, &st) || (size_t)st.st_size < sizeof(rt_shm)) {
      fprintf(stderr, "throttle-rt: %s holds %ld bytes, the shared block needs %zu (another runtime version?)\n", path,
              (long)st.st_size, sizeof(rt_shm));
      return 2;
    }
  }
  S = mmap(NULL, sizeof(rt_shm), PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  close(fd);
  if (S == MAP_FAILED) {
    fprintf(stderr, "throttle-rt: cannot map %s: %s\n", path, strerror(errno));
    return 2;
  }
  if (atomic_load(&S->magic) != RT_MAGIC || S->version != RT_VERSION || S->size != sizeof(rt_shm)) {
    fprintf(stderr, "throttle-rt: %s is not an initialised shared block of this version\n", path);
    return 2;
  }
  if (S->cfg.controller != ctrl_kind() || (int)S->n_params != ctrl_n_params()) {
    fprintf(stderr, "throttle-rt: the block asks for controller %d with %u parameters, this binary runs %d with %d\n",
            S->cfg.controller, S->n_params, ctrl_kind(), ctrl_n_params());
    return 2;
  }
  if (!(S->cfg.period_s >= 1e-4 && S->cfg.period_s <= 0.1) || S->cfg.debounce < 1) {
    fprintf(stderr, "throttle-rt: bad configuration (period %g s, debounce %d)\n", S->cfg.period_s, S->cfg.debounce);
    return 2;
  }
  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_stop;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGTERM, &sa, NULL);
  sigaction(SIGINT, &sa, NULL);
  sigaction(SIGHUP, &sa, NULL);
  sa.sa_handler = on_fatal;
  for (i = 0; i < (int)(sizeof fatal / sizeof fatal[0]); ++i) sigaction(fatal[i], &sa, NULL);
  signal(SIGPIPE, SIG_IGN);
  atexit(at_exit_coast);
  /* the supervisor's death ends the loop through the catchable path (coast, exit) at once; a hung
     supervisor is caught by its heartbeat (cfg.sup_timeout_s) */
  (void)prctl(PR_SET_PDEATHSIG, SIGTERM);
  rt_realtime(&S->cfg, note, sizeof note);
  fprintf(stderr, "throttle-rt: %s, controller %d, %s\n", rt_version(), ctrl_kind(), note);
  if (rt_run(S, &o, &stop_flag)) {
    fprintf(stderr, "throttle-rt: %s\n", hal_error());
    S->exit_code = 3;
    return 3;
  }
  S->exit_code = 0;
  return 0;
}
