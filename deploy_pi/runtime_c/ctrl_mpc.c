/* The MPC in C: one period is the CasADi-generated prep (thr_prep.c: observer, compensation and
 * the QP parameter p from mpc_throttle.control.mpc's own functions), then one of three QP
 * back-ends, chosen by thr_gen.h:
 *   RT_CTRL_OSQP - the embedded OSQP that mpc_throttle.codegen.osqp_c generates (thr_mpc_solve);
 *   RT_CTRL_DAQP - DAQP (vendored C, MIT) on the same QP: an exact active-set solve, hot-started;
 *   RT_CTRL_EMPC - the explicit law of mpc_throttle.codegen.explicit_c (thr_empc_eval).
 * Then u = sat(w0 + c), or the saturated LQR tail law when a solve fails (MPC.step), and
 * v_prev = u - u_c.  set_params: new QP matrices (OSQP/DAQP), new observer, and the disturbance
 * estimate and v_prev rebased by the change of the compensation at the last (r, estimated angle):
 * d + delta, v_prev - delta (thr_rebase, CasADi-generated from mpc.rebase_disturbance), so neither
 * the QP's offset c = u_c - d nor its previous net input v_prev + d jumps, and u does not. */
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
   thr_gen.h.  The target is the alpha_ref the loop's setpoint limit heads to (target = r: no ramp
   ahead, pi = 0, the Python step's target=None). */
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
static double xhat[3], v_prev, r_prev; /* r_prev: the last period's reference [rad] */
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
  thr_prep_work(&a, &r, &iw, &w);
  if (a > 8 || r > 4 || iw > WMAX || w > WMAX) return -2;
  thr_rebase_work(&a, &r, &iw, &w);
  if (a > 8 || r > 4 || iw > WMAX || w > WMAX) return -2;
  memcpy(ps_cur, ps, sizeof(double) * (size_t)ctrl_n_params());
  if (load_form(ps_cur)) return -1;
  xhat[0] = y0;
  xhat[1] = xhat[2] = 0.0;
  v_prev = 0.0;
  r_prev = r0;
  region = 0;
  return 0;
}

static double fallback(const double *p) {
  double w = -(ps_cur[PS_KLQR] * p[P_E] + ps_cur[PS_KLQR + 1] * p[P_OMEGA]);
  double u = w + p[P_C];
  return u < -U_MAX ? -U_MAX : (u > U_MAX ? U_MAX : u);
}

int ctrl_step(double r, double y, double target, double *u) {
  const double *arg[8];
  double *res_[3], xn[3], p[NPAR], u_c, w0 = NAN;
  int ok = 1;
  if (!isfinite(r) || !isfinite(y) || !isfinite(target)) return -3; /* mpc.check_inputs */
  arg[0] = xhat;
  arg[1] = &v_prev;
  arg[2] = &r;
  arg[3] = &y;
  arg[4] = ps_cur;
  arg[5] = ps_cur + PS_OBS;
  arg[6] = &target;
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
  r_prev = r;
  return 0;
}

/* 0 swapped; -1 refused (a non-finite value or rebase: the old set stays in use); -2 the new QP
   form failed to load and the old one could not be restored (the law is unusable: a fault). */
int ctrl_set_params(const double *ps) {
  const double *arg[5];
  double *res_[2], xn[3], vn;
  int i, n = ctrl_n_params();
  for (i = 0; i < n; ++i)
    if (!isfinite(ps[i])) return -1;
  arg[0] = xhat;
  arg[1] = &v_prev;
  arg[2] = &r_prev;
  arg[3] = ps_cur; /* the parameters in use (theta first) */
  arg[4] = ps;
  res_[0] = xn;
  res_[1] = &vn;
  if (thr_rebase(arg, res_, iw_buf, w_buf, 0)) return -1;
  if (!isfinite(xn[0]) || !isfinite(xn[1]) || !isfinite(xn[2]) || !isfinite(vn)) return -1;
  if (load_form(ps)) return load_form(ps_cur) ? -2 : -1;
  memcpy(ps_cur, ps, sizeof(double) * (size_t)n);
  memcpy(xhat, xn, sizeof xhat);
  v_prev = vn;
#if RT_CTRL_KIND == 4
  region = 0;
#endif
  return 0;
}
