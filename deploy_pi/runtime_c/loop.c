/* The 500 Hz loop: absolute deadlines t0 + k*T (clock_nanosleep TIMER_ABSTIME: errors never
 * accumulate), read -> cycle -> apply or coast -> log, deadline statistics, skipped releases.
 * deploy_pi/loop.py's ControlLoop.run, with the same order of work and the same overrun rule. */
#define _GNU_SOURCE
#include <math.h>
#include <sched.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>

#include "ctrl.h"
#include "hal.h"
#include "rt.h"

int rt_realtime(const rt_config *c, char *note, size_t n) {
  size_t used = 0;
  note[0] = '\0';
  if (c->cpu >= 0) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(c->cpu, &set);
    used += (size_t)snprintf(note + used, n - used, sched_setaffinity(0, sizeof set, &set) ? "affinity not permitted; " : "cpu %d; ", c->cpu);
  }
  if (c->realtime_priority > 0 && used < n) {
    struct sched_param sp;
    memset(&sp, 0, sizeof sp);
    sp.sched_priority = c->realtime_priority;
    used += (size_t)snprintf(note + used, n - used, sched_setscheduler(0, SCHED_FIFO, &sp) ? "SCHED_FIFO not permitted; " : "SCHED_FIFO %d; ", c->realtime_priority);
  }
  if (c->lock_memory && used < n)
    used += (size_t)snprintf(note + used, n - used, mlockall(MCL_CURRENT | MCL_FUTURE) ? "mlockall not permitted" : "memory locked");
  return 0;
}

/* Run the loop on an initialised shared block until the cycle count, a QUIT command or *stop.
 * The bridge coasts before the first cycle and after the last one.  Returns 0, or -1 when the
 * hardware could not be opened (hal_error() says why). */
int rt_run(rt_shm *S, const hal_options *o, volatile int *stop) {
  const rt_config *c = &S->cfg;
  rt_loop *L;
  uint64_t P = (uint64_t)llround(c->period_s * 1e9), t0;
  int64_t k = 0, misses = 0, skipped = 0;
  double overran = 0.0;
  if (hal_open(S, o)) return -1;
  L = rt_loop_new(S);
  if (L == NULL) {
    hal_close();
    return -1;
  }
  bridge_start();
  bridge_coast();
  {
    double v1 = NAN, v2 = NAN;
    int ok = hal_read(&v1, &v2) == 0;
    rt_loop_start(L, v1, v2, ok);
  }
  atomic_store(&S->state, RT_ST_RUNNING | RT_ST_COASTING);
  t0 = hal_now_ns() + 5 * P;
  while (!*stop && !rt_loop_quit(L) && (c->n_cycles <= 0 || k < c->n_cycles)) {
    uint64_t release = t0 + (uint64_t)k * P, start, end;
    double v1 = NAN, v2 = NAN, u = 0.0, late;
    int adc_ok, action;
    hal_sleep_until_ns(release);
    start = hal_now_ns();
    late = start > release ? (double)(start - release) * 1e-9 : 0.0;
    adc_ok = hal_read(&v1, &v2) == 0;
    if (!adc_ok) { /* one retry in the cycle: the two reads take ~0.2 ms of the 2 ms */
      atomic_fetch_add(&S->adc_retries, 1);
      adc_ok = hal_read(&v1, &v2) == 0;
    }
    action = rt_cycle(L, k, v1, v2, adc_ok, late > overran ? late : overran, start, &u);
    if (action == RT_ACT_APPLY)
      bridge_apply(u);
    else if (action == RT_ACT_COAST)
      bridge_coast();
    atomic_store_explicit(&S->loop_beat_ns, rt_now_ns(), memory_order_release);
    hal_after_cycle(L, k);
    end = hal_now_ns();
    rt_log(L, k, late, (double)(end - start) * 1e-9);
    if (end > release + P) ++misses;
    overran = ((double)end - (double)release - (double)P) * 1e-9;
    ++k;
    if (end > release + 2 * P) { /* whole periods lost: skip to the next release after now */
      int64_t skip = (int64_t)ceil((double)(end - release) / (double)P) - 1;
      k += skip;
      skipped += skip;
      misses += skip;
    }
    atomic_store(&S->misses, misses);
    atomic_store(&S->skipped, skipped);
  }
  bridge_coast();
  hal_close();
  atomic_store(&S->state, RT_ST_EXITED | RT_ST_COASTING);
  rt_loop_free(L);
  return 0;
}
