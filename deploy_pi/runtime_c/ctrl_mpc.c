/* The MPC in C: one period is the CasADi-generated prep (thr_prep.c: observer, compensation and
 * the QP parameter p from mpc_throttle.control.mpc's own functions), then one of three QP
 * back-ends, chosen by thr_gen.h:
 *   RT_CTRL_OSQP - the embedded OSQP that mpc_throttle.codegen.osqp_c generates (thr_mpc_solve);
 *   RT_CTRL_DAQP - DAQP (vendored C, MIT) on the same QP: an exact active-set solve, hot-started;
 *   RT_CTRL_EMPC - the explicit law of mpc_throttle.codegen.explicit_c (thr_empc_eval).
 * Then u = sat(w0 + c), or the saturated LQR tail law when a solve fails (MPC.step), and
 * v_prev = u - u_c.  set_params: new QP matrices (OSQP/DAQP), new observer, and the disturbance
 * estimate rebased by the change of the spring feed-forward at the estimated angle
 * (mpc.rebase_disturbance), so u does not jump. */
#include <math.h>
#include <string.h>

#include "ctrl.h"
#include "rt.h"
#include "thr_gen.h"
#include "thr_prep.h"

/* RT_CTRL_KIND (thr_gen.h) is a number for the preprocessor: 2 OSQP, 3 DAQP, 4 explicit (rt.h) */

#define NTH 12
#define NOBS 15
#define PS_OBS 12
#define PS_KLQR 27
#define PS_FORM 29
#define NNZP (NZ * (NZ + 1) / 2)
#define NNZA (NZ * NC)
#define P_E 0
#define P_OMEGA 1
#define P_C 3
#define U_MAX 100.0
#define WMAX 4096

/* NPAR (5, plus one preview force per move block) and NPV (the preview map, M x (N+1)) come from
   thr_gen.h.  The loop passes no separate target: the target is r (no ramp ahead, pi = 0). */
#define OFF_PX PS_FORM
#define OFF_AX (OFF_PX + NNZP)
#define OFF_F (OFF_AX + NNZA)
#define OFF_F0 (OFF_F + NZ * NPAR)
#define OFF_W (OFF_F0 + NZ)
#define OFF_S (OFF_W + NC)
#if RT_CTRL_KIND == 4
#define OFF_PV PS_FORM
#else
#define OFF_PV (OFF_S + NC * NPAR)
#endif
#define N_PS (OFF_PV + NPV)

static double ps_cur[N_PS];
static double xhat[3], v_prev;
static int region;
static long n_fallback;
static double w_buf[WMAX];
static int iw_buf[WMAX];

#if RT_CTRL_KIND == 2
int thr_mpc_solve(const double *p, double *z);
int thr_mpc_update(const double *Px, const double *Ax, const double *F, const double *f, const double *W,
                   const double *S);
#elif RT_CTRL_KIND == 4
double thr_empc_eval(const double *p, int *region);
#elif RT_CTRL_KIND == 3
#include "api.h"
#include "utils.h"
static double H_d[NZ * NZ], G_d[NC * NZ], f_q[NZ], bu[NC], bl[NC];
static int sense[NC];
static DAQPProblem qp;
static DAQPWorkspace work;
static DAQPResult res;
static double x_sol[NZ], lam_sol[NC];
static int daqp_ready;

static void dense_from_ps(const double *ps) {
  int i, j, k = 0;
  for (j = 0; j < NZ; ++j)
    for (i = 0; i <= j; ++i, ++k) H_d[i * NZ + j] = H_d[j * NZ + i] = ps[OFF_PX + k];
  for (j = 0, k = 0; j < NZ; ++j)
    for (i = 0; i < NC; ++i, ++k) G_d[i * NZ + j] = ps[OFF_AX + k];
}

static int daqp_setup(const double *ps) {
  int i;
  dense_from_ps(ps);
  for (i = 0; i < NZ; ++i) f_q[i] = ps[OFF_F0 + i];
  for (i = 0; i < NC; ++i) {
    bu[i] = ps[OFF_W + i];
    bl[i] = -DAQP_INF;
    sense[i] = 0;
  }
  if (daqp_ready) {
    return daqp_update_ldp(DAQP_UPDATE_Rinv + DAQP_UPDATE_M + DAQP_UPDATE_v + DAQP_UPDATE_d, &work, &qp) < 0 ? -1 : 0;
  }
  memset(&qp, 0, sizeof qp);
  memset(&work, 0, sizeof work);
  qp.n = NZ;
  qp.m = NC;
  qp.ms = 0;
  qp.H = H_d;
  qp.f = f_q;
  qp.A = G_d;
  qp.bupper = bu;
  qp.blower = bl;
  qp.sense = sense;
  qp.nh = 0;
  if (setup_daqp(&qp, &work, NULL) < 0) return -1;
  res.x = x_sol;
  res.lam = lam_sol;
  daqp_ready = 1;
  return 0;
}
#endif

int ctrl_kind(void) { return RT_CTRL_KIND; }
int ctrl_n_params(void) { return N_PS; }
long ctrl_fallbacks(void) { return n_fallback; }

static double spring_ff(const double *t, double th) {
  /* T_s(th)/K (spec eq. 6), in the order of mpc_throttle.model.spring.spring_torque */
  double ts;
  const double J = t[0], K = t[1];
  const double lhm = t[4], lhp = t[5], mm = t[6], mp = t[7], km = t[8], kp = t[9];
  (void)J;
  if (th > lhp)
    ts = mp + kp * (th - lhp);
  else if (th < lhm)
    ts = -mm - km * (lhm - th);
  else
    ts = -mm + ((mp + mm) / (lhp - lhm)) * (th - lhm);
  return ts / K;
}

static int load_form(const double *ps) {
#if RT_CTRL_KIND == 2
  return thr_mpc_update(ps + OFF_PX, ps + OFF_AX, ps + OFF_F, ps + OFF_F0, ps + OFF_W, ps + OFF_S) ? -1 : 0;
#elif RT_CTRL_KIND == 3
  return daqp_setup(ps);
#else
  (void)ps;
  return 0;
#endif
}

int ctrl_init(const double *ps, double y0, double r0) {
  int a, r, iw, w;
  (void)r0;
  thr_prep_work(&a, &r, &iw, &w);
  if (a > 8 || r > 4 || iw > WMAX || w > WMAX) return -2;
  memcpy(ps_cur, ps, sizeof(double) * (size_t)ctrl_n_params());
  if (load_form(ps_cur)) return -1;
  xhat[0] = y0;
  xhat[1] = xhat[2] = 0.0;
  v_prev = 0.0;
  region = 0;
  return 0;
}

static double fallback(const double *p) {
  double w = -(ps_cur[PS_KLQR] * p[P_E] + ps_cur[PS_KLQR + 1] * p[P_OMEGA]);
  double u = w + p[P_C];
  return u < -U_MAX ? -U_MAX : (u > U_MAX ? U_MAX : u);
}

int ctrl_step(double r, double y, double *u) {
  const double *arg[8];
  double *res_[3], xn[3], p[NPAR], u_c, w0 = NAN;
  int ok = 1;
  if (!isfinite(r) || !isfinite(y)) return -3; /* mpc.check_inputs: the observer would not recover */
  arg[0] = xhat;
  arg[1] = &v_prev;
  arg[2] = &r;
  arg[3] = &y;
  arg[4] = ps_cur;
  arg[5] = ps_cur + PS_OBS;
  arg[6] = &r; /* target: r itself */
  arg[7] = ps_cur + OFF_PV;
  res_[0] = xn;
  res_[1] = p;
  res_[2] = &u_c;
  if (thr_prep(arg, res_, iw_buf, w_buf, 0)) return -1;
#if RT_CTRL_KIND == 2
  {
    double z[NZ];
    int i;
    ok = thr_mpc_solve(p, z) == 1;
    for (i = 0; i < NZ; ++i) ok = ok && isfinite(z[i]);
    w0 = z[0];
  }
#elif RT_CTRL_KIND == 3
  {
    int i, j;
    for (i = 0; i < NZ; ++i) {
      double acc = ps_cur[OFF_F0 + i];
      for (j = 0; j < NPAR; ++j) acc += ps_cur[OFF_F + i * NPAR + j] * p[j];
      f_q[i] = acc;
    }
    for (i = 0; i < NC; ++i) {
      double acc = ps_cur[OFF_W + i];
      for (j = 0; j < NPAR; ++j) acc += ps_cur[OFF_S + i * NPAR + j] * p[j];
      bu[i] = acc;
    }
    ok = daqp_update_ldp(DAQP_UPDATE_v + DAQP_UPDATE_d, &work, &qp) >= 0;
    if (ok) {
      daqp_solve(&res, &work);
      ok = res.exitflag > 0 && isfinite(x_sol[0]);
      w0 = x_sol[0];
    }
  }
#else
  w0 = thr_empc_eval(p, &region);
  ok = isfinite(w0);
#endif
  if (ok) {
    double v = w0 + p[P_C];
    *u = v < -U_MAX ? -U_MAX : (v > U_MAX ? U_MAX : v);
  } else {
    *u = fallback(p);
    ++n_fallback;
  }
  memcpy(xhat, xn, sizeof xhat);
  v_prev = *u - u_c;
  return 0;
}

int ctrl_set_params(const double *ps) {
  double delta = spring_ff(ps, xhat[0]) - spring_ff(ps_cur, xhat[0]);
  if (!isfinite(delta)) return -1;
  if (load_form(ps)) return -1;
  memcpy(ps_cur, ps, sizeof(double) * (size_t)ctrl_n_params());
  xhat[2] -= delta;
#if RT_CTRL_KIND == 4
  region = 0;
#endif
  return 0;
}
