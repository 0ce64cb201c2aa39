/* The controller of the C loop: one law per binary, chosen when the runtime is generated
 * (thr_gen.h: RT_CTRL_KIND).  The parameter set (one buffer of the shared block) is
 *   [0, 12)  ThrottleParams in FIELD_UNITS order (SI)
 *   PID:  [12, 21)  the scheduled gains (K_P, K_I, K_D) below / inside / above limp-home
 *   MPC:  [12, 27)  observer (Phi_a row-major 3x3, Gamma_a, L); [27, 29) K_lqr (the fallback)
 *         then the QP form: Px (upper triangle of H, column-major), Ax (G column-major), F, f, W, S
 *         (OSQP and DAQP; the explicit law keeps its generated table).
 * deploy_pi/runtime_c/__init__.py packs it from the Python law (pack_params).
 */
#ifndef THR_CTRL_H
#define THR_CTRL_H

int ctrl_kind(void);
int ctrl_n_params(void);
/* A fresh state for a plate at y0 [rad] with reference r0 [rad]; 0 ok. */
int ctrl_init(const double *ps, double y0, double r0);
/* One period: r the shaped reference, y the angle, target the alpha_ref the setpoint limit heads
 * to [rad] (target = r: no ramp ahead, the Python laws' target=None); u [%]; 0 ok, < 0 the law
 * failed (the loop latches OUTPUT). */
int ctrl_step(double r, double y, double target, double *u);
/* New parameters without a bump (the Python laws' set_params); 0 ok. */
int ctrl_set_params(const double *ps);
/* Solver statistics: failed solves (fallback used), steps. */
long ctrl_fallbacks(void);

#endif
