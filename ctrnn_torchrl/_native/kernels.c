/* Native kernels of ctrnn-torchrl: the CTRNN recurrence (Eqs. 6, 8, 10, 11) with its
 * hand-written BPTT, the pendulum of Eq. 14, and one fused rollout of network + pendulum.
 *
 * Every learner e and every trial b is computed by the same code in the same order,
 * whatever else shares the batch: a learner's numbers do not depend on its batch-mates
 * (ATen's vectorised elementwise kernels compute the tail of a tensor with scalar code,
 * so torch.sigmoid of one element depends on where it lies in the tensor).
 * Built with -ffp-contract=off: no fused multiply-adds, so the float arithmetic is that
 * of the source, as in the Python reference.
 *
 * This file includes itself twice to define the scan for float (_f32) and double (_f64).
 */
#ifndef REAL
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <stdlib.h>

#define REAL float
#define REAL_IS_FLOAT 1
#define FN(name) name##_f32
#define SQRT sqrtf
#include __FILE__
#undef REAL
#undef REAL_IS_FLOAT
#undef FN
#undef SQRT
#define REAL double
#define REAL_IS_FLOAT 0
#define FN(name) name##_f64
#define SQRT sqrt
#include __FILE__
#undef REAL
#undef REAL_IS_FLOAT
#undef FN
#undef SQRT

/* ---------------------------------------------------------------- train_epochs across learners in SIMD lanes
 * The same arithmetic as train_epochs_f32, in the same order, with LANES learners side by side: lane l of
 * group g is learner g * LANES + l. Every lane computes what the scalar code computes for its learner (the
 * compiler vectorises the loops over lanes; there is no operation across lanes), so the results are the
 * scalar path's bit for bit, and a learner's numbers still do not depend on its batch-mates. */
#define LANES 16
#define LOOP for (int l = 0; l < LANES; l++)

__attribute__((optimize("O3"))) void train_epochs_lanes_f32(const int64_t *dims, const int64_t *rec, const float *coefs, const float *learner,
                            const float *obs, const float *next_obs, const float *u_real, const float *reward,
                            const uint8_t *mask, const float *value0, float **p,
                            float **adam_m, float **adam_v, const double *adam, double *out) {
    const int64_t E = dims[0], M = dims[1], T = dims[2], I = dims[3], H = dims[4], S = dims[5], R = dims[6];
    const int64_t epochs = dims[7], P = dims[8], pi = dims[9], vi = dims[10], ai = dims[11];
    const float c_pred = coefs[0], c_value = coefs[1], c_action = coefs[2], dt = coefs[3];
    const int64_t MT = M * T;
    const int64_t sizes[5] = {I * H, R * H, H, H * S, S};
    const int64_t nw = sizes[0] + sizes[1] + sizes[2] + sizes[3] + sizes[4];
    const double lr = adam[0], b1 = adam[1], b2 = adam[2], eps = adam[3], step0 = adam[4];
    typedef float lane_t[LANES];
    typedef double dlane_t[LANES];
    /* lane-major copies of one group's weights, Adam moments, leak coefficients and data */
    lane_t *w = malloc(sizeof(lane_t) * nw), *am = malloc(sizeof(lane_t) * nw), *av = malloc(sizeof(lane_t) * nw);
    lane_t *coef = malloc(sizeof(lane_t) * 3 * S);
    lane_t *ob = malloc(sizeof(lane_t) * MT * I), *nob = malloc(sizeof(lane_t) * MT * (P > 0 ? P : 1));
    lane_t *ur = malloc(sizeof(lane_t) * MT), *rw = malloc(sizeof(lane_t) * MT), *mk = malloc(sizeof(lane_t) * MT);
    lane_t *v0 = value0 ? malloc(sizeof(lane_t) * MT) : NULL;
    lane_t *sr = malloc(sizeof(lane_t) * MT * (R > 0 ? R : 1)), *sh = malloc(sizeof(lane_t) * MT * H);
    lane_t *sy = malloc(sizeof(lane_t) * MT * S), *sprev = malloc(sizeof(lane_t) * MT * S);
    lane_t *act = malloc(sizeof(lane_t) * MT * S), *g_act = malloc(sizeof(lane_t) * MT * S);
    lane_t *td = malloc(sizeof(lane_t) * MT);
    lane_t *u = malloc(sizeof(lane_t) * S), *d = malloc(sizeof(lane_t) * H), *z = malloc(sizeof(lane_t) * S);
    lane_t *gu = malloc(sizeof(lane_t) * S), *gy = malloc(sizeof(lane_t) * S), *gh = malloc(sizeof(lane_t) * H);
    lane_t *gr = malloc(sizeof(lane_t) * (R > 0 ? R : 1));
    dlane_t *acc = malloc(sizeof(dlane_t) * (nw + 3 * S));
    lane_t *w_in = w, *w_rec = w_in + sizes[0], *b_h = w_rec + sizes[1], *w_out = b_h + sizes[2], *b_out = w_out + sizes[3];
    lane_t *decay = coef, *gain = coef + S, *offset = coef + 2 * S;
    for (int64_t g0 = 0; g0 < E; g0 += LANES) {
        int live[LANES];
        lane_t phi, kk, inv;
        double count[LANES];
        LOOP live[l] = g0 + l < E;
        /* gather */
        LOOP {
            const int64_t e = live[l] ? g0 + l : g0;
            int64_t off = 0;
            for (int q = 0; q < 5; q++) {
                for (int64_t c = 0; c < sizes[q]; c++) {
                    w[off + c][l] = live[l] ? p[q][e * sizes[q] + c] : 0.0f;
                    am[off + c][l] = live[l] ? adam_m[q][e * sizes[q] + c] : 0.0f;
                    av[off + c][l] = live[l] ? adam_v[q][e * sizes[q] + c] : 0.0f;
                }
                off += sizes[q];
            }
            for (int q = 0; q < 3; q++)
                for (int64_t s = 0; s < S; s++) coef[q * S + s][l] = p[5 + q][e * S + s];
            phi[l] = learner[e * 2];
            kk[l] = dt / learner[e * 2 + 1];
            count[l] = 0.0;
            for (int64_t i = 0; i < MT; i++) {
                const int on = live[l] && mask[e * MT + i];
                mk[i][l] = on ? 1.0f : 0.0f;
                if (on) count[l] += 1.0;
                for (int64_t c = 0; c < I; c++) ob[i * I + c][l] = obs[(e * MT + i) * I + c];
                for (int64_t c = 0; c < P; c++) nob[i * P + c][l] = next_obs[(e * MT + i) * P + c];
                ur[i][l] = u_real[e * MT + i];
                rw[i][l] = reward[e * MT + i];
                if (v0) v0[i][l] = value0[e * MT + i];
            }
            inv[l] = (float)(1.0 / (count[l] > 1.0 ? count[l] : 1.0));
        }
        for (int64_t ep = 0; ep < epochs; ep++) {
            /* forward (Eqs. 6, 8, 10, 11), from the reset state */
            for (int64_t b = 0; b < M; b++) {
                for (int64_t s = 0; s < S; s++) LOOP u[s][l] = 0.0f;
                for (int64_t t = 0; t < T; t++) {
                    const int64_t i = b * T + t;
                    lane_t *r = sr + i * R, *h = sh + i * H, *y = sy + i * S, *pv = sprev + i * S, *x = ob + i * I;
                    for (int64_t s = 0; s < S; s++) LOOP pv[s][l] = u[s][l];
                    for (int64_t q = 0; q < R; q++) LOOP r[q][l] = sig_f32(u[rec[q]][l]);
                    for (int64_t j = 0; j < H; j++) LOOP d[j][l] = b_h[j][l];
                    for (int64_t c = 0; c < I; c++)
                        for (int64_t j = 0; j < H; j++) LOOP d[j][l] = d[j][l] + x[c][l] * w_in[c * H + j][l];
                    for (int64_t q = 0; q < R; q++)
                        for (int64_t j = 0; j < H; j++) LOOP d[j][l] = d[j][l] + r[q][l] * w_rec[q * H + j][l];
                    for (int64_t j = 0; j < H; j++) LOOP h[j][l] = sig_f32(d[j][l]);
                    for (int64_t s = 0; s < S; s++) LOOP z[s][l] = b_out[s][l];
                    for (int64_t j = 0; j < H; j++)
                        for (int64_t s = 0; s < S; s++) LOOP z[s][l] = z[s][l] + h[j][l] * w_out[j * S + s][l];
                    for (int64_t s = 0; s < S; s++) LOOP y[s][l] = sig_f32(z[s][l]);
                    for (int64_t s = 0; s < S; s++)
                        LOOP u[s][l] = (offset[s][l] + decay[s][l] * u[s][l]) + gain[s][l] * y[s][l];
                    for (int64_t s = 0; s < S; s++) LOOP act[i * S + s][l] = sig_f32(u[s][l]);
                }
            }
            /* Eq. 5 */
            for (int64_t i = 0; i < MT; i++) {
                const int last = (i % T) == T - 1;
                LOOP {
                    const float m = mk[i][l];
                    const float v = (v0 ? v0[i][l] : act[i * S + vi][l]) * m;
                    const float vn = last ? 0.0f : (v0 ? v0[i + 1][l] : act[(i + 1) * S + vi][l]) * mk[i + 1][l];
                    td[i][l] = ((1.0f - kk[l]) * vn + kk[l] * rw[i][l] * m - v) * m;
                }
            }
            /* the gradients of the three mean losses (Eqs. 12-13) w.r.t. the activations */
            double l_pred[LANES], l_val[LANES], l_act[LANES], td_sum[LANES], vmax[LANES];
            LOOP { l_pred[l] = l_val[l] = l_act[l] = td_sum[l] = 0; vmax[l] = -INFINITY; }
            for (int64_t i = 0; i < MT; i++) {
                for (int64_t s = 0; s < S; s++) LOOP g_act[i * S + s][l] = 0.0f;
                LOOP {
                    if (mk[i][l] == 0.0f) continue;
                    const float v = act[i * S + vi][l];
                    const float stored = v0 ? v0[i][l] : v;
                    const float dv = v - (stored + td[i][l]);
                    const float gx = phi[l] * td[i][l];
                    const float gate = 1.0f / (1.0f + exp_f32(-gx));
                    const float du = act[i * S + ai][l] - ur[i][l];
                    l_val[l] += 0.5 * (double)dv * (double)dv;
                    l_act[l] += 0.5 * (double)gate * (double)du * (double)du;
                    g_act[i * S + vi][l] += c_value * dv * inv[l];
                    g_act[i * S + ai][l] += c_action * gate * du * inv[l];
                    if (pi >= 0) {
                        for (int64_t q = 0; q < P; q++) {
                            const float dp = act[i * S + pi + q][l] - nob[i * P + q][l];
                            l_pred[l] += 0.5 * (double)dp * (double)dp;
                            g_act[i * S + pi + q][l] += c_pred * dp * inv[l];
                        }
                    }
                    td_sum[l] += td[i][l];
                    if (v > vmax[l]) vmax[l] = v;
                }
            }
            if (ep == epochs - 1) {
                LOOP {
                    if (!live[l]) continue;
                    const int64_t e = g0 + l;
                    const double n = count[l] > 1.0 ? count[l] : 1.0;
                    out[e * 6 + 0] = l_pred[l] / n; out[e * 6 + 1] = l_val[l] / n; out[e * 6 + 2] = l_act[l] / n;
                    out[e * 6 + 3] = td_sum[l]; out[e * 6 + 4] = count[l]; out[e * 6 + 5] = vmax[l];
                }
            }
            /* BPTT, each trial from its last step; the weight gradients summed over trials, then time, in double */
            for (int64_t c = 0; c < nw + 3 * S; c++) LOOP acc[c][l] = 0.0;
            dlane_t *a_w_in = acc, *a_w_rec = a_w_in + sizes[0], *a_b_h = a_w_rec + sizes[1], *a_w_out = a_b_h + sizes[2];
            dlane_t *a_b_out = a_w_out + sizes[3];
            for (int64_t b = 0; b < M; b++) {
                for (int64_t s = 0; s < S; s++) LOOP gu[s][l] = 0.0f;
                for (int64_t t = T - 1; t >= 0; t--) {
                    const int64_t i = b * T + t;
                    lane_t *r = sr + i * R, *h = sh + i * H, *y = sy + i * S, *x = ob + i * I;
                    for (int64_t s = 0; s < S; s++) LOOP {
                        const float a = act[i * S + s][l];
                        gu[s][l] = gu[s][l] + g_act[i * S + s][l] * (a * (1.0f - a));
                    }
                    for (int64_t s = 0; s < S; s++) LOOP gy[s][l] = gu[s][l] * (gain[s][l] * (y[s][l] * (1.0f - y[s][l])));
                    for (int64_t j = 0; j < H; j++) LOOP gh[j][l] = 0.0f;
                    for (int64_t s = 0; s < S; s++)
                        for (int64_t j = 0; j < H; j++) LOOP gh[j][l] = gh[j][l] + gy[s][l] * w_out[j * S + s][l];
                    for (int64_t j = 0; j < H; j++) LOOP gh[j][l] = gh[j][l] * (h[j][l] * (1.0f - h[j][l]));
                    /* (the leak coefficients are not trained here: their gradients are not needed) */
                    for (int64_t s = 0; s < S; s++) LOOP a_b_out[s][l] += (double)gy[s][l];
                    for (int64_t j = 0; j < H; j++) {
                        for (int64_t s = 0; s < S; s++) LOOP a_w_out[j * S + s][l] += (double)h[j][l] * (double)gy[s][l];
                        LOOP a_b_h[j][l] += (double)gh[j][l];
                    }
                    for (int64_t q = 0; q < R; q++)
                        for (int64_t j = 0; j < H; j++) LOOP a_w_rec[q * H + j][l] += (double)r[q][l] * (double)gh[j][l];
                    for (int64_t c = 0; c < I; c++)
                        for (int64_t j = 0; j < H; j++) LOOP a_w_in[c * H + j][l] += (double)x[c][l] * (double)gh[j][l];
                    for (int64_t s = 0; s < S; s++) LOOP gu[s][l] = gu[s][l] * decay[s][l];
                    for (int64_t q = 0; q < R; q++) LOOP gr[q][l] = 0.0f;
                    for (int64_t j = 0; j < H; j++)
                        for (int64_t q = 0; q < R; q++) LOOP gr[q][l] = gr[q][l] + gh[j][l] * w_rec[q * H + j][l];
                    for (int64_t q = 0; q < R; q++) LOOP {
                        gu[rec[q]][l] = gu[rec[q]][l] + gr[q][l] * (r[q][l] * (1.0f - r[q][l]));
                    }
                }
            }
            /* Adam */
            const double step = step0 + (double)ep + 1.0;
            const double bc1 = 1.0 - pow(b1, step), bc2s = sqrt(1.0 - pow(b2, step));
            const float step_size = (float)(lr / bc1), rb2s = (float)bc2s, reps = (float)eps;
            const float omb1 = (float)(1.0 - b1), rb2 = (float)b2, omb2 = (float)(1.0 - b2);
            for (int64_t c = 0; c < nw; c++) LOOP {
                const float gq = (float)acc[c][l];
                am[c][l] = am[c][l] + omb1 * (gq - am[c][l]);
                av[c][l] = av[c][l] * rb2 + omb2 * (gq * gq);
                const float denom = sqrtf(av[c][l]) / rb2s + reps;
                w[c][l] = w[c][l] - step_size * (am[c][l] / denom);
            }
        }
        /* scatter */
        LOOP {
            if (!live[l]) continue;
            const int64_t e = g0 + l;
            int64_t off = 0;
            for (int q = 0; q < 5; q++) {
                for (int64_t c = 0; c < sizes[q]; c++) {
                    p[q][e * sizes[q] + c] = w[off + c][l];
                    adam_m[q][e * sizes[q] + c] = am[off + c][l];
                    adam_v[q][e * sizes[q] + c] = av[off + c][l];
                }
                off += sizes[q];
            }
        }
    }
    free(w); free(am); free(av); free(coef); free(ob); free(nob); free(ur); free(rw); free(mk); free(v0);
    free(sr); free(sh); free(sy); free(sprev); free(act); free(g_act); free(td);
    free(u); free(d); free(z); free(gu); free(gy); free(gh); free(gr); free(acc);
}
#undef LOOP


/* ---------------------------------------------------------------- pendulum (Eq. 14) */

/* sin and cos for double in plain arithmetic (Cody-Waite reduction by pi/2 and fdlibm's kernels on
 * [-pi/4, pi/4], within 1 ulp for the angles of a trial), so that loops over pendulums vectorise and a
 * vector lane computes what the scalar code does. */
static inline void sincos_d(double x, double *s, double *c) {
    const double fn = floor(x * 6.36619772367581382433e-01 + 0.5);
    double y = x - fn * 1.57079632673412561417e+00;
    y = y - fn * 6.07710050650619224932e-11;
    const double z = y * y;
    const double rs = 8.33333333332248946124e-03 + z * (-1.98412698298579493134e-04 + z * (2.75573137070700676789e-06
                      + z * (-2.50507602534068634195e-08 + z * 1.58969099521155010221e-10)));
    const double sn = y + (z * y) * (-1.66666666666666324348e-01 + z * rs);
    const double rc = z * (4.16666666666666019037e-02 + z * (-1.38888888888741095749e-03 + z * (2.48015872894767294178e-05
                      + z * (-2.75573143513906633035e-07 + z * (2.08757232129817482790e-09 + z * -1.13596475577881948265e-11)))));
    const double hz = 0.5 * z, w = 1.0 - hz;
    const double cs = w + (((1.0 - w) - hz) + z * rc);
    const int64_t q = ((int64_t)fn) & 3;
    *s = q == 0 ? sn : (q == 1 ? cs : (q == 2 ? -sn : -cs));
    *c = q == 0 ? cs : (q == 1 ? -sn : (q == 2 ? -cs : sn));
}

static inline double sin_d(double x) { double s, c; sincos_d(x, &s, &c); return s; }
static inline double cos_d(double x) { double s, c; sincos_d(x, &s, &c); return c; }

/* n classical RK4 (integrator 0) or explicit Euler (1) steps of size h of
 * theta'' = a sin(theta) + b theta' + drive; the same operations, in the same order,
 * as ctrnn_torchrl/envs/pendulum.py. */
static inline void advance_one(double *theta_p, double *omega_p, double drive, double a, double b,
                               double h, int64_t n, int64_t integrator) {
    double theta = *theta_p, omega = *omega_p;
    if (integrator == 0) {
        double hh = 0.5 * h, h6 = h / 6.0;
        for (int64_t i = 0; i < n; i++) {
            double k1 = a * sin_d(theta) + b * omega + drive;
            double omega2 = omega + hh * k1;
            double k2 = a * sin_d(theta + hh * omega) + b * omega2 + drive;
            double omega3 = omega + hh * k2;
            double k3 = a * sin_d(theta + hh * omega2) + b * omega3 + drive;
            double omega4 = omega + h * k3;
            double k4 = a * sin_d(theta + h * omega3) + b * omega4 + drive;
            theta = theta + h6 * (omega + 2.0 * (omega2 + omega3) + omega4);
            omega = omega + h6 * (k1 + 2.0 * (k2 + k3) + k4);
        }
    } else {
        for (int64_t i = 0; i < n; i++) {
            double acc = a * sin_d(theta) + b * omega + drive;
            theta = theta + h * omega;
            omega = omega + h * acc;
        }
    }
    *theta_p = theta;
    *omega_p = omega;
}

void pendulum_advance(int64_t count, double *theta, double *omega, const double *drive, double a, double b,
                      double h, int64_t n, int64_t integrator) {
    for (int64_t i = 0; i < count; i++) advance_one(theta + i, omega + i, drive[i], a, b, h, n, integrator);
}

/* ---------------------------------------------------------------- fused rollout */

static inline float observe_angle(float theta, int64_t mapping) {
    const float two_pi = (float)(2.0 * M_PI), four_pi = (float)(4.0 * M_PI);
    float o;
    if (mapping == 0) {
        o = (theta + two_pi) / four_pi;
    } else {
        float m = fmodf(theta, two_pi);
        if (m != 0.0f && m < 0.0f) m += two_pi;
        o = m / two_pi;
    }
    return o < 0.0f ? 0.0f : (o > 1.0f ? 1.0f : o);
}

/* dims: E, B, T, I, H, S, R, value_idx, action_idx, noise_len, max_steps, substeps, integrator, mapping, full_obs
 * envp: a, b, h, inertia, max_torque, velocity_scale, action_low, action_high, over_rotation
 * params: w_in [E,I,H], w_rec [E,R,H], b_h [E,H], w_out [E,H,S], b_out [E,S], decay, gain, offset [E,S]
 * noise [E,B,noise_len] (action units). outs, all [E,B,T,...]:
 *  0 obs [I] f32, 1 theta f32, 2 theta_dot f32, 3 state [S] f32, 4 is_init u8, 5 step_count i64,
 *  6 episode_reward f32, 7 act [S] f32, 8 next state [S] f32, 9 action f32, 10 next obs [I] f32,
 *  11 next theta f32, 12 next theta_dot f32, 13 reward f32, 14 next episode_reward f32,
 *  15 next step_count i64, 16 terminated u8, 17 truncated u8
 * The B pendulums of a learner run RL at a time side by side (lanes; the network's weights shared), each
 * lane computing what one pendulum alone would. */
#define RL 8
#define RLOOP for (int l = 0; l < RL; l++)
__attribute__((optimize("O3"))) void rollout(const int64_t *dims, const int64_t *rec, const double *envp,
                                             const float **params, const float *noise, void **outs) {
    const int64_t E = dims[0], B = dims[1], T = dims[2], I = dims[3], H = dims[4], S = dims[5], R = dims[6];
    const int64_t ai = dims[8], NL = dims[9], max_steps = dims[10], nsub = dims[11];
    const int64_t integrator = dims[12], mapping = dims[13]; /* dims[14]: full_obs (I == 2) */
    const double a = envp[0], bcoef = envp[1], h = envp[2], inertia = envp[3], max_torque = envp[4];
    const float vscale = (float)envp[5], low = (float)envp[6], high = (float)envp[7];
    const double limit = envp[8];
    const float span = high - low;
    float *o_obs = outs[0], *o_th = outs[1], *o_thd = outs[2], *o_state = outs[3];
    uint8_t *o_init = outs[4];
    int64_t *o_step = outs[5];
    float *o_er = outs[6], *o_act = outs[7], *o_nstate = outs[8], *o_action = outs[9], *o_nobs = outs[10];
    float *o_nth = outs[11], *o_nthd = outs[12], *o_rew = outs[13], *o_ner = outs[14];
    int64_t *o_nstep = outs[15];
    uint8_t *o_term = outs[16], *o_trunc = outs[17];
    typedef float fl[RL];
    fl *u = malloc(sizeof(fl) * S), *r = malloc(sizeof(fl) * (R > 0 ? R : 1)), *hid = malloc(sizeof(fl) * H);
    fl *d = malloc(sizeof(fl) * H), *z = malloc(sizeof(fl) * S), *y = malloc(sizeof(fl) * S);
    fl *obs = malloc(sizeof(fl) * 2), *act = malloc(sizeof(fl) * S);
    for (int64_t e = 0; e < E; e++) {
        const float *w_in = params[0] + e * I * H, *w_rec = params[1] + e * R * H, *b_h = params[2] + e * H;
        const float *w_out = params[3] + e * H * S, *b_out = params[4] + e * S;
        const float *decay = params[5] + e * S, *gain = params[6] + e * S, *offset = params[7] + e * S;
        for (int64_t b0 = 0; b0 < B; b0 += RL) {
            int live[RL];
            int64_t tb[RL], step[RL];
            double theta[RL], omega[RL];
            float ep_reward[RL], action[RL], reward[RL];
            int init[RL], term[RL], trunc[RL];
            RLOOP {
                live[l] = b0 + l < B;
                tb[l] = e * B + (live[l] ? b0 + l : b0);
                theta[l] = omega[l] = 0.0;
                step[l] = 0;
                init[l] = 1;
                ep_reward[l] = 0.0f;
            }
            for (int64_t k = 0; k < S; k++) RLOOP u[k][l] = 0.0f;
            RLOOP {
                obs[0][l] = observe_angle((float)theta[l], mapping);
                float v = 0.5f + (float)omega[l] * vscale;
                obs[1][l] = v < 0.0f ? 0.0f : (v > 1.0f ? 1.0f : v);
            }
            for (int64_t t = 0; t < T; t++) {
                for (int64_t k = 0; k < S; k++) RLOOP u[k][l] = init[l] ? 0.0f : u[k][l];
                for (int l = 0; l < RL; l++) {
                    if (!live[l]) continue;
                    const int64_t i = tb[l] * T + t;
                    for (int64_t k = 0; k < I; k++) o_obs[i * I + k] = obs[k][l];
                    o_th[i] = (float)theta[l];
                    o_thd[i] = (float)omega[l];
                    for (int64_t k = 0; k < S; k++) o_state[i * S + k] = u[k][l];
                    o_init[i] = (uint8_t)init[l];
                    o_step[i] = step[l];
                    o_er[i] = ep_reward[l];
                }
                /* the network's step (step_f32's arithmetic, per lane) */
                for (int64_t q = 0; q < R; q++) RLOOP r[q][l] = sig_f32(u[rec[q]][l]);
                for (int64_t j = 0; j < H; j++) RLOOP d[j][l] = b_h[j];
                for (int64_t c = 0; c < I; c++)
                    for (int64_t j = 0; j < H; j++) RLOOP d[j][l] = d[j][l] + obs[c][l] * w_in[c * H + j];
                for (int64_t q = 0; q < R; q++)
                    for (int64_t j = 0; j < H; j++) RLOOP d[j][l] = d[j][l] + r[q][l] * w_rec[q * H + j];
                for (int64_t j = 0; j < H; j++) RLOOP hid[j][l] = sig_f32(d[j][l]);
                for (int64_t k = 0; k < S; k++) RLOOP z[k][l] = b_out[k];
                for (int64_t j = 0; j < H; j++)
                    for (int64_t k = 0; k < S; k++) RLOOP z[k][l] = z[k][l] + hid[j][l] * w_out[j * S + k];
                for (int64_t k = 0; k < S; k++) RLOOP y[k][l] = sig_f32(z[k][l]);
                for (int64_t k = 0; k < S; k++) RLOOP u[k][l] = (offset[k] + decay[k] * u[k][l]) + gain[k] * y[k][l];
                for (int64_t k = 0; k < S; k++) RLOOP act[k][l] = sig_f32(u[k][l]);
                /* the head, the exploration noise, the pendulum (Eq. 14), the reward (Sec. 3) */
                RLOOP {
                    float av = low + span * act[ai][l];
                    const int64_t st = step[l] < NL ? step[l] : NL - 1;
                    av = av + noise[tb[l] * NL + st];
                    action[l] = av;
                }
                RLOOP {
                    float av = action[l];
                    av = av < low ? low : (av > high ? high : av);
                    action[l] = av;
                    double torque = (double)av;
                    torque = torque > -max_torque ? torque : -max_torque;
                    torque = torque < max_torque ? torque : max_torque;
                    advance_one(&theta[l], &omega[l], torque / inertia, a, bcoef, h, nsub, integrator);
                    term[l] = fabs(theta[l]) > limit;
                    const double c = (1.0 - cos_d(theta[l])) / 2.0;
                    reward[l] = term[l] ? -1.0f : (float)(c * c);
                    step[l] += 1;
                    ep_reward[l] = ep_reward[l] + reward[l];
                    trunc[l] = step[l] >= max_steps;
                    obs[0][l] = observe_angle((float)theta[l], mapping);
                    float v = 0.5f + (float)omega[l] * vscale;
                    obs[1][l] = v < 0.0f ? 0.0f : (v > 1.0f ? 1.0f : v);
                }
                for (int l = 0; l < RL; l++) {
                    if (!live[l]) continue;
                    const int64_t i = tb[l] * T + t;
                    for (int64_t k = 0; k < S; k++) {
                        o_nstate[i * S + k] = u[k][l];
                        o_act[i * S + k] = act[k][l];
                    }
                    o_action[i] = action[l];
                    for (int64_t k = 0; k < I; k++) o_nobs[i * I + k] = obs[k][l];
                    o_nth[i] = (float)theta[l];
                    o_nthd[i] = (float)omega[l];
                    o_rew[i] = reward[l];
                    o_ner[i] = ep_reward[l];
                    o_nstep[i] = step[l];
                    o_term[i] = (uint8_t)term[l];
                    o_trunc[i] = (uint8_t)trunc[l];
                }
                RLOOP {
                    init[l] = 0;
                    if (term[l] || trunc[l]) { /* the rollout resets this pendulum and goes on */
                        theta[l] = omega[l] = 0.0;
                        step[l] = 0;
                        ep_reward[l] = 0.0f;
                        init[l] = 1;
                        obs[0][l] = observe_angle(0.0f, mapping);
                        float v = 0.5f;
                        obs[1][l] = v;
                    }
                }
            }
        }
    }
    free(u); free(r); free(hid); free(d); free(z); free(y); free(obs); free(act);
}
#undef RLOOP

#else /* ------------------------------------------------ the scan, for REAL = float, double */

#if REAL_IS_FLOAT
/* exp for float by Cody-Waite reduction and Cephes' polynomial (within ~1 ulp of expf), written in plain
 * arithmetic so that the compiler can vectorise the loops that call it: a vector lane computes exactly what
 * the scalar code does. */
static inline float FN(exp)(float x) {
    x = x > 88.3762626647949f ? 88.3762626647949f : (x < -87.3365478515625f ? -87.3365478515625f : x);
    float n = floorf(x * 1.44269504088896341f + 0.5f);
    float r = x - n * 0.693359375f;
    r = r - n * -2.12194440e-4f;
    float z = r * r;
    float y = ((((1.9875691500e-4f * r + 1.3981999507e-3f) * r + 8.3334519073e-3f) * r + 4.1665795894e-2f) * r
               + 1.6666665459e-1f) * r + 5.0000001201e-1f;
    y = y * z + r + 1.0f;
    int32_t bits = ((int32_t)n + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return y * scale;
}
#else
static inline double FN(exp)(double x) { return exp(x); }
#endif

static inline REAL FN(sig)(REAL x) { return (REAL)1 / ((REAL)1 + FN(exp)(-x)); }

/* One step of Eqs. 6, 8, 10 for one trial: u <- offset + decay u + gain y. Saves r, h, y.
 * The loops run over the outputs innermost (each output's sum in the order of its inputs). */
static inline void FN(step)(int64_t I, int64_t H, int64_t S, int64_t R, const int64_t *rec, const REAL *x, REAL *u,
                            const REAL *w_in, const REAL *w_rec, const REAL *b_h, const REAL *w_out,
                            const REAL *b_out, const REAL *decay, const REAL *gain, const REAL *offset,
                            REAL *r, REAL *h, REAL *y) {
    REAL d[H > 0 ? H : 1], z[S > 0 ? S : 1];
    for (int64_t k = 0; k < R; k++) r[k] = u[rec[k]];
    for (int64_t k = 0; k < R; k++) r[k] = FN(sig)(r[k]);
    for (int64_t j = 0; j < H; j++) d[j] = b_h[j];
    for (int64_t i = 0; i < I; i++)
        for (int64_t j = 0; j < H; j++) d[j] = d[j] + x[i] * w_in[i * H + j];
    for (int64_t k = 0; k < R; k++)
        for (int64_t j = 0; j < H; j++) d[j] = d[j] + r[k] * w_rec[k * H + j];
    for (int64_t j = 0; j < H; j++) h[j] = FN(sig)(d[j]);
    for (int64_t s = 0; s < S; s++) z[s] = b_out[s];
    for (int64_t j = 0; j < H; j++)
        for (int64_t s = 0; s < S; s++) z[s] = z[s] + h[j] * w_out[j * S + s];
    for (int64_t s = 0; s < S; s++) y[s] = FN(sig)(z[s]);
    for (int64_t s = 0; s < S; s++) u[s] = (offset[s] + decay[s] * u[s]) + gain[s] * y[s];
}

/* dims: E, B, T, I, H, S, R. x [E,B,T,I], u0 [E,B,S], reset [E,B,T] or NULL, active [E,B] or NULL.
 * Writes states u(t+1) and activations sigmoid(u(t+1)) [E,B,T,S], and saves r [E,B,T,R], h [.., H],
 * y [.., S] and the state entering each step prev [.., S]. Inactive trials are zeros. */
void FN(scan_forward)(const int64_t *dims, const int64_t *rec, const REAL *x, const REAL *u0, const uint8_t *reset,
                      const uint8_t *active, const REAL **p, REAL *states, REAL *act, REAL *sr, REAL *sh, REAL *sy,
                      REAL *sprev) {
    const int64_t E = dims[0], B = dims[1], T = dims[2], I = dims[3], H = dims[4], S = dims[5], R = dims[6];
    REAL *u = malloc(sizeof(REAL) * (S > 0 ? S : 1));
    for (int64_t e = 0; e < E; e++) {
        const REAL *w_in = p[0] + e * I * H, *w_rec = p[1] + e * R * H, *b_h = p[2] + e * H;
        const REAL *w_out = p[3] + e * H * S, *b_out = p[4] + e * S;
        const REAL *decay = p[5] + e * S, *gain = p[6] + e * S, *offset = p[7] + e * S;
        for (int64_t b = 0; b < B; b++) {
            const int64_t tb = e * B + b;
            if (active && !active[tb]) {
                memset(states + tb * T * S, 0, sizeof(REAL) * T * S);
                memset(act + tb * T * S, 0, sizeof(REAL) * T * S);
                memset(sr + tb * T * R, 0, sizeof(REAL) * T * R);
                memset(sh + tb * T * H, 0, sizeof(REAL) * T * H);
                memset(sy + tb * T * S, 0, sizeof(REAL) * T * S);
                memset(sprev + tb * T * S, 0, sizeof(REAL) * T * S);
                continue;
            }
            memcpy(u, u0 + tb * S, sizeof(REAL) * S);
            for (int64_t t = 0; t < T; t++) {
                const int64_t i = tb * T + t;
                if (reset && reset[i]) memset(u, 0, sizeof(REAL) * S);
                memcpy(sprev + i * S, u, sizeof(REAL) * S);
                FN(step)(I, H, S, R, rec, x + i * I, u, w_in, w_rec, b_h, w_out, b_out, decay, gain, offset,
                         sr + i * R, sh + i * H, sy + i * S);
                for (int64_t s = 0; s < S; s++) {
                    states[i * S + s] = u[s];
                    act[i * S + s] = FN(sig)(u[s]);
                }
            }
        }
    }
    free(u);
}

/* BPTT of scan_forward. g_states, g_act: the upstream gradients [E,B,T,S] (either may be NULL).
 * grads: g_x [E,B,T,I] (or NULL), g_u0 [E,B,S], g_w_in [E,I,H], g_w_rec [E,R,H], g_b_h [E,H],
 * g_w_out [E,H,S], g_b_out [E,S], g_decay, g_gain, g_offset [E,S]. Each learner's weight gradients are
 * summed over its trials in order, then over time from the last step, in double. */
void FN(scan_backward)(const int64_t *dims, const int64_t *rec, const REAL *x, const uint8_t *reset,
                       const uint8_t *active, const REAL **p, const REAL *act, const REAL *sr, const REAL *sh,
                       const REAL *sy, const REAL *sprev, const REAL *g_states, const REAL *g_act, REAL **g) {
    const int64_t E = dims[0], B = dims[1], T = dims[2], I = dims[3], H = dims[4], S = dims[5], R = dims[6];
    const int64_t nacc = I * H + R * H + H + H * S + 4 * S;
    double *acc = malloc(sizeof(double) * (nacc > 0 ? nacc : 1));
    REAL *gu = malloc(sizeof(REAL) * (2 * S + H + R + 3 + H * S + H * R));
    REAL *gy = gu + S, *gh = gy + S + 1, *gr = gh + H + 1, *w_out_t = gr + R + 1, *w_rec_t = w_out_t + H * S;
    REAL *g_x = g[0], *g_u0 = g[1];
    for (int64_t e = 0; e < E; e++) {
        const REAL *w_in = p[0] + e * I * H, *w_rec = p[1] + e * R * H;
        const REAL *w_out = p[3] + e * H * S;
        const REAL *decay = p[5] + e * S, *gain = p[6] + e * S;
        for (int64_t j = 0; j < H; j++) {
            for (int64_t s = 0; s < S; s++) w_out_t[s * H + j] = w_out[j * S + s];
            for (int64_t k = 0; k < R; k++) w_rec_t[j * R + k] = w_rec[k * H + j];
        }
        double *a_w_in = acc, *a_w_rec = a_w_in + I * H, *a_b_h = a_w_rec + R * H, *a_w_out = a_b_h + H;
        double *a_b_out = a_w_out + H * S, *a_decay = a_b_out + S, *a_gain = a_decay + S, *a_offset = a_gain + S;
        memset(acc, 0, sizeof(double) * nacc);
        for (int64_t b = 0; b < B; b++) {
            const int64_t tb = e * B + b;
            if (active && !active[tb]) {
                if (g_x) memset(g_x + tb * T * I, 0, sizeof(REAL) * T * I);
                memset(g_u0 + tb * S, 0, sizeof(REAL) * S);
                continue;
            }
            memset(gu, 0, sizeof(REAL) * S);
            for (int64_t t = T - 1; t >= 0; t--) {
                const int64_t i = tb * T + t;
                const REAL *r = sr + i * R, *h = sh + i * H, *y = sy + i * S, *prev = sprev + i * S;
                const REAL *xi = x + i * I;
                /* g = dL/du(t+1): from later steps, and from this step's state and activation */
                for (int64_t s = 0; s < S; s++) {
                    REAL gs = gu[s];
                    if (g_states) gs = gs + g_states[i * S + s];
                    if (g_act) {
                        const REAL av = act[i * S + s];
                        gs = gs + g_act[i * S + s] * (av * ((REAL)1 - av));
                    }
                    gu[s] = gs;
                }
                for (int64_t s = 0; s < S; s++) gy[s] = gu[s] * (gain[s] * (y[s] * ((REAL)1 - y[s])));
                for (int64_t j = 0; j < H; j++) gh[j] = 0;
                for (int64_t s = 0; s < S; s++)
                    for (int64_t j = 0; j < H; j++) gh[j] = gh[j] + gy[s] * w_out_t[s * H + j];
                for (int64_t j = 0; j < H; j++) gh[j] = gh[j] * (h[j] * ((REAL)1 - h[j]));
                for (int64_t s = 0; s < S; s++) {
                    a_decay[s] += (double)gu[s] * (double)prev[s];
                    a_gain[s] += (double)gu[s] * (double)y[s];
                    a_offset[s] += (double)gu[s];
                    a_b_out[s] += (double)gy[s];
                }
                for (int64_t j = 0; j < H; j++) {
                    for (int64_t s = 0; s < S; s++) a_w_out[j * S + s] += (double)h[j] * (double)gy[s];
                    a_b_h[j] += (double)gh[j];
                }
                for (int64_t k = 0; k < R; k++)
                    for (int64_t j = 0; j < H; j++) a_w_rec[k * H + j] += (double)r[k] * (double)gh[j];
                for (int64_t ii = 0; ii < I; ii++)
                    for (int64_t j = 0; j < H; j++) a_w_in[ii * H + j] += (double)xi[ii] * (double)gh[j];
                if (g_x) {
                    for (int64_t ii = 0; ii < I; ii++) {
                        REAL v = 0;
                        for (int64_t j = 0; j < H; j++) v = v + gh[j] * w_in[ii * H + j];
                        g_x[i * I + ii] = v;
                    }
                }
                /* dL/du(t): the leak, and the recurrent inputs of Eq. 6 */
                for (int64_t s = 0; s < S; s++) gu[s] = gu[s] * decay[s];
                for (int64_t k = 0; k < R; k++) gr[k] = 0;
                for (int64_t j = 0; j < H; j++)
                    for (int64_t k = 0; k < R; k++) gr[k] = gr[k] + gh[j] * w_rec_t[j * R + k];
                for (int64_t k = 0; k < R; k++) gu[rec[k]] = gu[rec[k]] + gr[k] * (r[k] * ((REAL)1 - r[k]));
                if (reset && reset[i]) memset(gu, 0, sizeof(REAL) * S);
            }
            memcpy(g_u0 + tb * S, gu, sizeof(REAL) * S);
        }
        REAL *outs[8] = {g[2] + e * I * H, g[3] + e * R * H, g[4] + e * H, g[5] + e * H * S,
                         g[6] + e * S, g[7] + e * S, g[8] + e * S, g[9] + e * S};
        const int64_t sizes[8] = {I * H, R * H, H, H * S, S, S, S, S};
        const double *src = acc;
        for (int k = 0; k < 8; k++) {
            for (int64_t m = 0; m < sizes[k]; m++) outs[k][m] = (REAL)src[m];
            src += sizes[k];
        }
    }
    free(acc);
    free(gu);
}

/* The OU recursion x[r, 0] = eps[r, 0], x[r, t] = a x[r, t - 1] + scale eps[r, t], row by row. */
void FN(ou_filter)(int64_t rows, int64_t T, const REAL *eps, REAL a, REAL scale, REAL *out) {
    for (int64_t r = 0; r < rows; r++) {
        const REAL *e = eps + r * T;
        REAL *x = out + r * T;
        x[0] = e[0];
        for (int64_t t = 1; t < T; t++) x[t] = a * x[t - 1] + scale * e[t];
    }
}


/* ---------------------------------------------------------------- one update's training, fused
 * The epochs of Adam on the actor-critic loss of Eqs. 12-13 (CTRNNActorCriticLoss) for each learner:
 * forward over its trials, the TD error (Eq. 5), the value target V + r_hat (Eq. 12), the gate
 * sigma(phi r_hat) (Eq. 13), the
 * gradients of the three losses (each a mean over the learner's valid steps), BPTT, one Adam step.
 * dims: E, M, T, I, H, S, R, epochs, P (prediction units), pred_idx (-1 none), value_idx, action_idx,
 *       recompute
 * coefs: prediction_coeff, value_coeff, action_coeff, dt
 * learner [E, 2]: phi, tau_value
 * data: obs [E,M,T,I], next_obs [E,M,T,P], u_real [E,M,T], reward [E,M,T], mask [E,M,T] u8, value0 [E,M,T] or NULL
 * p: w_in, w_rec, b_h, w_out, b_out (updated in place), decay, gain, offset
 * adam_m, adam_v: the five weights' Adam moments (updated in place); adam: lr, beta1, beta2, eps, step0
 * out [E, 6]: the last epoch's loss_prediction, loss_value, loss_action (each before its coefficient),
 *   sum of r_hat over valid steps, valid steps, max V over valid steps. */
void FN(train_epochs)(const int64_t *dims, const int64_t *rec, const REAL *coefs, const REAL *learner,
                      const REAL *obs, const REAL *next_obs, const REAL *u_real, const REAL *reward,
                      const uint8_t *mask, const REAL *value0, REAL **p, REAL **adam_m,
                      REAL **adam_v, const double *adam, double *out) {
    const int64_t E = dims[0], M = dims[1], T = dims[2], I = dims[3], H = dims[4], S = dims[5], R = dims[6];
    const int64_t epochs = dims[7], P = dims[8], pi = dims[9], vi = dims[10], ai = dims[11];
    /* dims[12]: recompute (value0 == NULL) */
    const REAL c_pred = coefs[0], c_value = coefs[1], c_action = coefs[2], dt = coefs[3];
    const int64_t MT = M * T;
    REAL *sr = malloc(sizeof(REAL) * MT * (R > 0 ? R : 1)), *sh = malloc(sizeof(REAL) * MT * H);
    REAL *sy = malloc(sizeof(REAL) * MT * S), *sprev = malloc(sizeof(REAL) * MT * S);
    REAL *states = malloc(sizeof(REAL) * MT * S), *act = malloc(sizeof(REAL) * MT * S);
    REAL *g_act = malloc(sizeof(REAL) * MT * S), *td = malloc(sizeof(REAL) * MT);
    REAL *u0 = calloc(M * S, sizeof(REAL)), *g_u0 = malloc(sizeof(REAL) * M * S);
    uint8_t *active = malloc(M);
    const int64_t sizes[5] = {I * H, R * H, H, H * S, S};
    REAL *grads[10];
    for (int k = 0; k < 5; k++) grads[k + 2] = malloc(sizeof(REAL) * sizes[k]);
    REAL *gcoef = malloc(sizeof(REAL) * 3 * S);
    grads[7] = gcoef; grads[8] = gcoef + S; grads[9] = gcoef + 2 * S;
    grads[0] = NULL; grads[1] = g_u0;
    const double lr = adam[0], b1 = adam[1], b2 = adam[2], eps = adam[3], step0 = adam[4];
    for (int64_t e = 0; e < E; e++) {
        const REAL phi = learner[e * 2], tau_v = learner[e * 2 + 1];
        const REAL k = dt / tau_v;
        const REAL *ob = obs + e * MT * I, *nob = next_obs + e * MT * P, *ur = u_real + e * MT;
        const REAL *rw = reward + e * MT, *v0 = value0 ? value0 + e * MT : NULL;
        const uint8_t *mk = mask + e * MT;
        double count = 0.0;
        for (int64_t b = 0; b < M; b++) {
            active[b] = 0;
            for (int64_t t = 0; t < T; t++) {
                if (mk[b * T + t]) { active[b] = 1; count += 1.0; }
            }
        }
        const REAL inv = (REAL)(1.0 / (count > 1.0 ? count : 1.0));
        REAL *pe[8] = {p[0] + e * sizes[0], p[1] + e * sizes[1], p[2] + e * sizes[2], p[3] + e * sizes[3],
                       p[4] + e * sizes[4], p[5] + e * S, p[6] + e * S, p[7] + e * S};
        const int64_t d1[7] = {1, M, T, I, H, S, R};
        for (int64_t ep = 0; ep < epochs; ep++) {
            FN(scan_forward)(d1, rec, ob, u0, NULL, active, (const REAL **)pe, states, act, sr, sh, sy, sprev);
            /* Eq. 5 on the (detached) values, then Eq. 12's target and Eq. 13's gate */
            double l_pred = 0, l_val = 0, l_act = 0, td_sum = 0, vmax = -INFINITY;
            for (int64_t b = 0; b < M; b++) {
                for (int64_t t = 0; t < T; t++) {
                    const int64_t i = b * T + t;
                    const REAL m = mk[i] ? (REAL)1 : (REAL)0;
                    const REAL v = (v0 ? v0[i] : act[i * S + vi]) * m;
                    const REAL vn = t + 1 < T ? (v0 ? v0[i + 1] : act[(i + 1) * S + vi]) * (mk[i + 1] ? (REAL)1 : (REAL)0)
                                              : (REAL)0;
                    td[i] = (((REAL)1 - k) * vn + k * rw[i] * m - v) * m;
                }
            }
            memset(g_act, 0, sizeof(REAL) * MT * S);
            for (int64_t i = 0; i < MT; i++) {
                if (!mk[i]) continue;
                const REAL v = act[i * S + vi];
                const REAL stored = v0 ? v0[i] : v;
                const REAL dv = v - (stored + td[i]);
                const REAL gx = phi * td[i];
                const REAL gate = (REAL)1 / ((REAL)1 + FN(exp)(-gx));
                const REAL du = act[i * S + ai] - ur[i];
                l_val += 0.5 * (double)dv * (double)dv;
                l_act += 0.5 * (double)gate * (double)du * (double)du;
                g_act[i * S + vi] += c_value * dv * inv;
                g_act[i * S + ai] += c_action * gate * du * inv;
                if (pi >= 0) {
                    for (int64_t q = 0; q < P; q++) {
                        const REAL dp = act[i * S + pi + q] - nob[i * P + q];
                        l_pred += 0.5 * (double)dp * (double)dp;
                        g_act[i * S + pi + q] += c_pred * dp * inv;
                    }
                }
                td_sum += td[i];
                if (v > vmax) vmax = v;
            }
            if (ep == epochs - 1) {
                const double n = count > 1.0 ? count : 1.0;
                out[e * 6 + 0] = l_pred / n; out[e * 6 + 1] = l_val / n; out[e * 6 + 2] = l_act / n;
                out[e * 6 + 3] = td_sum; out[e * 6 + 4] = count; out[e * 6 + 5] = vmax;
            }
            FN(scan_backward)(d1, rec, ob, NULL, active, (const REAL **)pe, act, sr, sh, sy, sprev, NULL, g_act, grads);
            /* Adam (torch.optim.Adam's update, no weight decay) */
            const double step = step0 + (double)ep + 1.0;
            const double bc1 = 1.0 - pow(b1, step), bc2s = sqrt(1.0 - pow(b2, step));
            const REAL step_size = (REAL)(lr / bc1), rb2s = (REAL)bc2s, reps = (REAL)eps;
            const REAL omb1 = (REAL)(1.0 - b1), rb2 = (REAL)b2, omb2 = (REAL)(1.0 - b2);
            for (int kq = 0; kq < 5; kq++) {
                REAL *w = pe[kq], *mm = adam_m[kq] + e * sizes[kq], *vv = adam_v[kq] + e * sizes[kq];
                const REAL *g = grads[kq + 2];
                for (int64_t q = 0; q < sizes[kq]; q++) {
                    mm[q] = mm[q] + omb1 * (g[q] - mm[q]);
                    vv[q] = vv[q] * rb2 + omb2 * (g[q] * g[q]);
                    const REAL denom = SQRT(vv[q]) / rb2s + reps;
                    w[q] = w[q] - step_size * (mm[q] / denom);
                }
            }
        }
    }
    free(sr); free(sh); free(sy); free(sprev); free(states); free(act); free(g_act); free(td);
    free(u0); free(g_u0); free(active); free(gcoef);
    for (int k = 0; k < 5; k++) free(grads[k + 2]);
}

/* Elementwise logistic sigmoid, the same code for every element. */
void FN(sigmoid)(int64_t n, const REAL *x, REAL *out) {
    for (int64_t i = 0; i < n; i++) out[i] = FN(sig)(x[i]);
}

#endif
