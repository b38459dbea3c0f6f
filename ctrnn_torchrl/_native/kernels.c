/* Native kernels of ctrnn-torchrl: the CTRNN recurrence (Eqs. 6, 8, 10, 11) and its hand-written BPTT, one
 * update's training of the actor-critic (Eqs. 5, 12, 13) with Adam, the pendulum of Eq. 14, and one fused rollout
 * of network and pendulum.
 *
 * Each computation is written once, for L lanes side by side: a work array p holds its element i of lane l at
 * p[i * L + l], V(p, i) below. A lane computes what it would compute alone (the compiler vectorises the loops over
 * lanes, and no operation mixes lanes), so a learner's numbers do not depend on its batch-mates, whether it is
 * trained alone (L = 1) or in one of the 16 lanes of a group, and a pendulum's do not depend on the 7 beside it in
 * a rollout. (ATen's vectorised kernels compute the tail of a tensor with scalar code: torch.sigmoid of an
 * element depends on where it lies in the tensor.) Built with -ffp-contract=off: no fused multiply-adds, so the
 * float arithmetic is that of the source, as in the Python reference.
 *
 * Python passes each kernel named structs (Shape, Net, Scan, Train, Rollout below), declared alike in
 * ctrnn_torchrl/_native/__init__.py. A kernel that needs work memory takes it in one allocation and returns
 * KERNEL_OK, or KERNEL_NO_MEMORY (having touched no output) when the allocation fails.
 *
 * The file includes itself twice, to define the network's kernels for float (_f32) and double (_f64).
 */
#ifndef REAL_BITS
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

enum { KERNEL_OK = 0, KERNEL_NO_MEMORY = 1 };

/* The learners trained side by side in SIMD lanes (train_epochs with lanes = train_lanes). */
#define TRAIN_LANES 16
const int64_t train_lanes = TRAIN_LANES;

/* The networks' sizes: E networks, B sequences (trials, pendulums) of T steps each. */
typedef struct {
    int64_t learners, trials, steps;
    int64_t inputs, hidden, units, recurrent; /* I, H, S (the output units, then the context units), R */
    const int64_t *rec;                       /* [R]: the units whose activations are the recurrent inputs */
} Shape;

/* The networks' parameters, [E, ...] each (float or double): Eqs. 6 and 8, and Eq. 10 as
 * u <- offset + decay u + gain y. */
typedef struct {
    void *w_in, *w_rec, *b_hidden, *w_out, *b_out, *decay, *gain, *offset;
} Net;

/* scan_forward and scan_backward; every array [E, B, T, ...] but u0 and g_u0 [E, B, S]. */
typedef struct {
    const void *x, *u0;                              /* the inputs [.., I], the state entering the first step */
    const uint8_t *reset, *active;                   /* or NULL: the state zeroed before a step; [E, B]: 0 skips */
    void *states, *act;                              /* u(t+1) and sigmoid(u(t+1)) [.., S] */
    void *saved_r, *saved_h, *saved_y, *saved_prev;  /* each step's recurrent inputs, hidden, y, entering state */
    const void *g_states, *g_act;                    /* the upstream gradients, either may be NULL */
    void *g_x, *g_u0;                                /* g_x may be NULL */
    Net grad;                                        /* the parameters' gradients */
} Scan;

/* train_epochs: `epochs` steps of Adam on CTRNNActorCriticLoss for each learner, on its trials [E, M, T, ...]. */
typedef struct {
    int64_t epochs, predicted;                           /* P entries of the observation predicted */
    int64_t prediction_unit, value_unit, action_unit;    /* prediction_unit -1: no prediction loss */
    double prediction_coeff, value_coeff, action_coeff, dt, td_lambda; /* td_lambda 0: TD(0) */
    const void *phi, *tau_value;                         /* [E] */
    const void *obs, *next_obs, *u_real, *reward, *value0; /* [.., I], [.., P], [..] x 3; value0 NULL: recomputed */
    const uint8_t *mask;
    Net moment1, moment2;                                /* Adam's moments of the five weights, updated in place */
    double lr, beta1, beta2, eps, step0;
    double *out; /* [E, 6]: the last epoch's three losses (before their coefficients), sum r_hat, steps, max V */
} Train;

/* rollout: the network (float) driving the pendulum of Eq. 14 for T control steps; every output [E, B, T, ...]. */
typedef struct {
    int64_t value_unit, action_unit, noise_steps, max_steps, substeps, integrator, mapping;
    double gravity, damping, h, inertia, max_torque, velocity_scale, action_low, action_high, over_rotation;
    const float *noise;                        /* [E, B, noise_steps] in action units, read at the step count */
    float *obs, *theta, *theta_dot, *state, *episode_reward, *act;
    float *next_state, *action, *next_obs, *next_theta, *next_theta_dot, *reward, *next_episode_reward;
    int64_t *step_count, *next_step_count;
    uint8_t *is_init, *terminated, *truncated;
} Rollout;

/* The eight parameter arrays of a network, in the order of Net: the five weights, then the leak. */
enum { N_PARAMS = 8, N_WEIGHTS = 5 };

static void param_sizes(const Shape *n, int64_t size[N_PARAMS]) {
    const int64_t I = n->inputs, H = n->hidden, S = n->units, R = n->recurrent;
    const int64_t sizes[N_PARAMS] = {I * H, R * H, H, H * S, S, S, S, S};
    memcpy(size, sizes, sizeof sizes);
}

static int64_t param_count(const Shape *n) {
    int64_t size[N_PARAMS], total = 0;
    param_sizes(n, size);
    for (int q = 0; q < N_PARAMS; q++) total += size[q];
    return total;
}

/* Where each parameter array starts when the eight lie one after the other in L lanes (the five weights
 * contiguous, for Adam). */
static void param_starts(const Shape *n, int L, int64_t at[N_PARAMS]) {
    int64_t size[N_PARAMS];
    param_sizes(n, size);
    at[0] = 0;
    for (int q = 1; q < N_PARAMS; q++) at[q] = at[q - 1] + size[q - 1] * L;
}

/* The eight arrays of one network's parameters (Net's order) with elements of type T, and a way to point them
 * into one block laid out by param_starts (a NULL block: all NULL). */
#define PARAMS(T) union { struct { T *w_in, *w_rec, *b_h, *w_out, *b_out, *decay, *gain, *offset; }; T *p[N_PARAMS]; }
#define POINT(params, block, at) \
    for (int q_ = 0; q_ < N_PARAMS; q_++) (params).p[q_] = (block) ? (block) + (at)[q_] : NULL

/* A kernel's work memory: one allocation cut into 64-byte aligned pieces. The code that cuts it runs twice,
 * first on an empty arena (base NULL, every piece NULL) that only counts, then on the allocated one. */
typedef struct {
    char *base;
    size_t used;
} Arena;

static void *take(Arena *a, int64_t count, size_t size) {
    void *p = a->base ? a->base + a->used : NULL;
    a->used += ((size_t)(count > 0 ? count : 0) * size + 63) & ~(size_t)63;
    return p;
}

static int open_arena(Arena *a) {
    a->base = aligned_alloc(64, a->used > 0 ? a->used : 64);
    a->used = 0;
    return a->base ? KERNEL_OK : KERNEL_NO_MEMORY;
}

/* count elements from lane src_lane of src (src_L lanes) to lane dst_lane of dst (dst_L lanes). */
#define COPY_LANE(count, dst, dst_L, dst_lane, src, src_L, src_lane) \
    for (int64_t c_ = 0; c_ < (count); c_++) (dst)[c_ * (dst_L) + (dst_lane)] = (src)[c_ * (src_L) + (src_lane)]

/* element i of lane l of a lane-major array; a loop over the L lanes */
#define V(p, i) ((p)[(int64_t)(i) * L + l])
#define LANES for (int l = 0; l < L; l++)
#define INLINE static inline __attribute__((always_inline))

#define REAL_BITS 32
#include __FILE__
#undef REAL_BITS
#define REAL_BITS 64
#include __FILE__
#undef REAL_BITS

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

/* The observation of pendulum lane l: the angle, and (I = 2) the speed scaled into [0, 1]. */
static inline void observe(float *obs, int L, int l, double theta, double omega, int64_t mapping, float vscale) {
    V(obs, 0) = observe_angle((float)theta, mapping);
    const float v = 0.5f + (float)omega * vscale;
    V(obs, 1) = v < 0.0f ? 0.0f : (v > 1.0f ? 1.0f : v);
}

/* One rollout of each learner's network (float) on its B pendulums, as env.rollout(T, policy,
 * break_when_any_done=False) of make_swingup_env: the head U = low + (high - low) O_U plus the noise, clamped;
 * Eq. 14 over the control step; the reward of Sec. 3; a pendulum over-rotated or timed out is reset and runs on.
 * The B pendulums of a learner run L at a time side by side, its network's weights shared by the lanes. */
#define ROLLOUT_LANES 8
int rollout(const Shape *n, const Net *net, const Rollout *arg) {
    enum { L = ROLLOUT_LANES };
    const Rollout ro = *arg; /* a copy, which the stores through its pointers cannot change */
    const int64_t E = n->learners, B = n->trials, T = n->steps, I = n->inputs, H = n->hidden, S = n->units;
    const int64_t R = n->recurrent, NL = ro.noise_steps;
    const float vscale = (float)ro.velocity_scale, low = (float)ro.action_low, high = (float)ro.action_high;
    const float span = high - low;
    Arena arena = {0};
    float *u, *r, *hid, *d, *z, *y, *obs, *act;
    for (int pass = 0; pass < 2; pass++) {
        if (pass == 1 && open_arena(&arena) != KERNEL_OK) return KERNEL_NO_MEMORY;
        u = take(&arena, S * L, sizeof(float)), r = take(&arena, R * L, sizeof(float));
        hid = take(&arena, H * L, sizeof(float)), d = take(&arena, H * L, sizeof(float));
        z = take(&arena, S * L, sizeof(float)), y = take(&arena, S * L, sizeof(float));
        obs = take(&arena, 2 * L, sizeof(float)), act = take(&arena, S * L, sizeof(float));
    }
    for (int64_t e = 0; e < E; e++) {
        const Weights_f32 w = weights_of_f32(net, n, e); /* one network for all lanes */
        for (int64_t b0 = 0; b0 < B; b0 += L) {
            int live[L], init[L], term[L], trunc[L];
            int64_t tb[L], step[L];
            double theta[L], omega[L];
            float ep_reward[L], action[L], reward[L];
            LANES {
                live[l] = b0 + l < B;
                tb[l] = e * B + (live[l] ? b0 + l : b0);
                theta[l] = omega[l] = 0.0;
                step[l] = 0;
                init[l] = 1;
                ep_reward[l] = 0.0f;
                observe(obs, L, l, theta[l], omega[l], ro.mapping, vscale);
            }
            for (int64_t k = 0; k < S; k++) LANES V(u, k) = 0.0f;
            for (int64_t t = 0; t < T; t++) {
                for (int64_t k = 0; k < S; k++) LANES V(u, k) = init[l] ? 0.0f : V(u, k);
                for (int l = 0; l < L; l++) {
                    if (!live[l]) continue;
                    const int64_t i = tb[l] * T + t;
                    for (int64_t k = 0; k < I; k++) ro.obs[i * I + k] = V(obs, k);
                    ro.theta[i] = (float)theta[l];
                    ro.theta_dot[i] = (float)omega[l];
                    for (int64_t k = 0; k < S; k++) ro.state[i * S + k] = V(u, k);
                    ro.is_init[i] = (uint8_t)init[l];
                    ro.step_count[i] = step[l];
                    ro.episode_reward[i] = ep_reward[l];
                }
                step_f32(L, 1, n, &w, obs, u, r, hid, y, d, z);
                for (int64_t k = 0; k < S; k++) LANES V(act, k) = sig_f32(V(u, k));
                LANES {
                    const int64_t at = step[l] < NL ? step[l] : NL - 1;
                    float av = low + span * V(act, ro.action_unit);
                    av = av + ro.noise[tb[l] * NL + at];
                    av = av < low ? low : (av > high ? high : av);
                    action[l] = av;
                    double torque = (double)av;
                    torque = torque > -ro.max_torque ? torque : -ro.max_torque;
                    torque = torque < ro.max_torque ? torque : ro.max_torque;
                    advance_one(&theta[l], &omega[l], torque / ro.inertia, ro.gravity, ro.damping, ro.h,
                                ro.substeps, ro.integrator);
                    term[l] = fabs(theta[l]) > ro.over_rotation;
                    const double c = (1.0 - cos_d(theta[l])) / 2.0;
                    reward[l] = term[l] ? -1.0f : (float)(c * c);
                    step[l] += 1;
                    ep_reward[l] = ep_reward[l] + reward[l];
                    trunc[l] = step[l] >= ro.max_steps;
                    observe(obs, L, l, theta[l], omega[l], ro.mapping, vscale);
                }
                for (int l = 0; l < L; l++) {
                    if (!live[l]) continue;
                    const int64_t i = tb[l] * T + t;
                    for (int64_t k = 0; k < S; k++) {
                        ro.next_state[i * S + k] = V(u, k);
                        ro.act[i * S + k] = V(act, k);
                    }
                    ro.action[i] = action[l];
                    for (int64_t k = 0; k < I; k++) ro.next_obs[i * I + k] = V(obs, k);
                    ro.next_theta[i] = (float)theta[l];
                    ro.next_theta_dot[i] = (float)omega[l];
                    ro.reward[i] = reward[l];
                    ro.next_episode_reward[i] = ep_reward[l];
                    ro.next_step_count[i] = step[l];
                    ro.terminated[i] = (uint8_t)term[l];
                    ro.truncated[i] = (uint8_t)trunc[l];
                }
                LANES {
                    init[l] = 0;
                    if (term[l] || trunc[l]) { /* the rollout resets this pendulum and goes on */
                        theta[l] = omega[l] = 0.0;
                        step[l] = 0;
                        ep_reward[l] = 0.0f;
                        init[l] = 1;
                        observe(obs, L, l, 0.0, 0.0, ro.mapping, vscale);
                    }
                }
            }
        }
    }
    free(arena.base);
    return KERNEL_OK;
}

#else /* ------------------------------------------------ the network, for REAL = float (_f32), double (_f64) */

#if REAL_BITS == 32
#define REAL float
#define FN(name) name##_f32
#define SQRT sqrtf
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
#define REAL double
#define FN(name) name##_f64
#define SQRT sqrt
static inline double FN(exp)(double x) { return exp(x); }
#endif

static inline REAL FN(sig)(REAL x) { return (REAL)1 / ((REAL)1 + FN(exp)(-x)); }

/* A network's parameters in L lanes, and their gradients, summed in double. */
typedef PARAMS(REAL) FN(Weights);
typedef PARAMS(double) FN(Grads);

/* Learner e's parameters in the [E, ...] arrays of net (its one lane; NULL arrays stay NULL). */
static FN(Weights) FN(weights_of)(const Net *net, const Shape *n, int64_t e) {
    void *const arrays[N_PARAMS] = {net->w_in, net->w_rec, net->b_hidden, net->w_out, net->b_out,
                                    net->decay, net->gain, net->offset};
    int64_t size[N_PARAMS];
    param_sizes(n, size);
    FN(Weights) w;
    for (int q = 0; q < N_PARAMS; q++) w.p[q] = arrays[q] ? (REAL *)arrays[q] + e * size[q] : NULL;
    return w;
}

/* A vector of 32 bytes (GCC's vector extension: each operation elementwise, in IEEE arithmetic), at any address. */
#define VEC (32 / (int)sizeof(REAL))
typedef REAL FN(Vec) __attribute__((vector_size(32), aligned(sizeof(REAL))));

/* out[k0 + q] += sum over i of in[i] m[i][k0 + q], for q < count VEC, the rows i < rows in order, the sums held
 * in registers through all the rows (count a constant where it is inlined). */
INLINE void FN(rows_block)(const int64_t rows, const int64_t cols, const int64_t k0, const int count,
                           const REAL *restrict in, const REAL *restrict m, REAL *restrict out) {
    FN(Vec) a[8];
    for (int q = 0; q < count; q++) a[q] = *(const FN(Vec) *)(out + k0 + q * VEC);
    for (int64_t i = 0; i < rows; i++) {
        const REAL *restrict row = m + i * cols + k0, v = in[i];
        for (int q = 0; q < count; q++) a[q] = a[q] + v * *(const FN(Vec) *)(row + q * VEC);
    }
    for (int q = 0; q < count; q++) *(FN(Vec) *)(out + k0 + q * VEC) = a[q];
}

/* out[k] += sum over i of in[i] m[i][k], for k < cols, the rows i < rows in order: a product through a matrix
 * stored by its rows, read in memory order (each out[k] a sum of the same terms in the same order as by columns).
 * The columns go in blocks whose sums stay in registers through all the rows (not inlined, so that they do),
 * from eight vectors wide down to one, then one by one: the same sums, without a load and a store per row. */
static __attribute__((noinline)) void FN(add_rows)(const int64_t rows, const int64_t cols, const REAL *restrict in,
                                                   const REAL *restrict m, REAL *restrict out) {
    int64_t k0 = 0;
    for (; k0 + 8 * VEC <= cols; k0 += 8 * VEC) FN(rows_block)(rows, cols, k0, 8, in, m, out);
    if (k0 + 4 * VEC <= cols) FN(rows_block)(rows, cols, k0, 4, in, m, out), k0 += 4 * VEC;
    if (k0 + 2 * VEC <= cols) FN(rows_block)(rows, cols, k0, 2, in, m, out), k0 += 2 * VEC;
    if (k0 + VEC <= cols) FN(rows_block)(rows, cols, k0, 1, in, m, out), k0 += VEC;
    for (int64_t i = 0; i < rows; i++)
        for (int64_t k = k0; k < cols; k++) out[k] = out[k] + in[i] * m[i * cols + k];
}
#undef VEC

/* One step of Eqs. 6, 8 and 10 in L lanes: the recurrent inputs r = sigmoid(u[rec]), the hidden units h (Eq. 6),
 * y (Eq. 8), u <- offset + decay u + gain y (Eq. 10). Each output's sum runs over its inputs in order; d [H] and
 * z [S] are scratch. The weights w have WL lanes: L (a network per lane) or 1 (one network for every lane). */
#define W(p, i) ((p)[(int64_t)(i) * WL + (WL > 1 ? l : 0)])
INLINE void FN(step)(const int L, const int WL, const Shape *n, const FN(Weights) *w, const REAL *restrict x,
                     REAL *restrict u, REAL *restrict r, REAL *restrict h, REAL *restrict y, REAL *restrict d,
                     REAL *restrict z) {
    const int64_t I = n->inputs, H = n->hidden, S = n->units, R = n->recurrent;
    for (int64_t k = 0; k < R; k++) LANES V(r, k) = FN(sig)(V(u, n->rec[k]));
    for (int64_t j = 0; j < H; j++) LANES V(d, j) = W(w->b_h, j);
    if (L == 1 && WL == 1) { /* one sequence: the same sums through add_rows */
        FN(add_rows)(I, H, x, w->w_in, d);
        FN(add_rows)(R, H, r, w->w_rec, d);
    } else {
        for (int64_t c = 0; c < I; c++)
            for (int64_t j = 0; j < H; j++) LANES V(d, j) = V(d, j) + V(x, c) * W(w->w_in, c * H + j);
        for (int64_t k = 0; k < R; k++)
            for (int64_t j = 0; j < H; j++) LANES V(d, j) = V(d, j) + V(r, k) * W(w->w_rec, k * H + j);
    }
    for (int64_t j = 0; j < H; j++) LANES V(h, j) = FN(sig)(V(d, j));
    for (int64_t s = 0; s < S; s++) LANES V(z, s) = W(w->b_out, s);
    if (L == 1 && WL == 1)
        FN(add_rows)(H, S, h, w->w_out, z);
    else
        for (int64_t j = 0; j < H; j++)
            for (int64_t s = 0; s < S; s++) LANES V(z, s) = V(z, s) + V(h, j) * W(w->w_out, j * S + s);
    for (int64_t s = 0; s < S; s++) LANES V(y, s) = FN(sig)(V(z, s));
    for (int64_t s = 0; s < S; s++)
        LANES V(u, s) = (W(w->offset, s) + W(w->decay, s) * V(u, s)) + W(w->gain, s) * V(y, s);
}
#undef W

/* BPTT through one step: g comes in as dL/du(t+1) (from the later steps and this step's outputs) and leaves as
 * dL/du(t). The parameters' gradients add up in acc, the leak's only where acc has them; g_x (or NULL) gets
 * dL/dx(t). gy [S], gh [H] and gr [R] are scratch. With one lane (L = 1), wt (or NULL) holds w_out, w_rec and
 * w_in transposed ([S][H], [H][R] and [H][I]): the three products through them then read memory in order, each
 * sum still over the same terms in the same order, so the numbers are those of w. The three matrices' gradients
 * add up in acc where acc has them (NULL: contract_rows sums them after the loop). */
INLINE void FN(step_back)(const int L, const Shape *n, const FN(Weights) *w, const FN(Weights) *wt,
                          const REAL *restrict x, const REAL *restrict r, const REAL *restrict h,
                          const REAL *restrict y, const REAL *restrict prev, REAL *restrict g, REAL *restrict gy,
                          REAL *restrict gh, REAL *restrict gr, const FN(Grads) *acc, REAL *restrict g_x) {
    const int64_t I = n->inputs, H = n->hidden, S = n->units, R = n->recurrent;
    const int transposed = L == 1 && wt != NULL;
    for (int64_t s = 0; s < S; s++) LANES V(gy, s) = V(g, s) * (V(w->gain, s) * (V(y, s) * ((REAL)1 - V(y, s))));
    for (int64_t j = 0; j < H; j++) LANES V(gh, j) = 0;
    if (transposed)
        FN(add_rows)(S, H, gy, wt->w_out, gh);
    else
        for (int64_t s = 0; s < S; s++)
            for (int64_t j = 0; j < H; j++) LANES V(gh, j) = V(gh, j) + V(gy, s) * V(w->w_out, j * S + s);
    for (int64_t j = 0; j < H; j++) LANES V(gh, j) = V(gh, j) * (V(h, j) * ((REAL)1 - V(h, j)));
    if (acc->decay)
        for (int64_t s = 0; s < S; s++) LANES {
            V(acc->decay, s) += (double)V(g, s) * (double)V(prev, s);
            V(acc->gain, s) += (double)V(g, s) * (double)V(y, s);
            V(acc->offset, s) += (double)V(g, s);
        }
    for (int64_t s = 0; s < S; s++) LANES V(acc->b_out, s) += (double)V(gy, s);
    for (int64_t j = 0; j < H; j++) LANES V(acc->b_h, j) += (double)V(gh, j);
    if (acc->w_out) {
        for (int64_t j = 0; j < H; j++)
            for (int64_t s = 0; s < S; s++) LANES V(acc->w_out, j * S + s) += (double)V(h, j) * (double)V(gy, s);
        for (int64_t k = 0; k < R; k++)
            for (int64_t j = 0; j < H; j++) LANES V(acc->w_rec, k * H + j) += (double)V(r, k) * (double)V(gh, j);
        for (int64_t c = 0; c < I; c++)
            for (int64_t j = 0; j < H; j++) LANES V(acc->w_in, c * H + j) += (double)V(x, c) * (double)V(gh, j);
    }
    if (g_x && transposed) {
        for (int64_t c = 0; c < I; c++) g_x[c] = 0;
        FN(add_rows)(H, I, gh, wt->w_in, g_x);
    } else if (g_x)
        for (int64_t c = 0; c < I; c++) LANES {
            REAL v = 0;
            for (int64_t j = 0; j < H; j++) v = v + V(gh, j) * V(w->w_in, c * H + j);
            V(g_x, c) = v;
        }
    /* dL/du(t): the leak, and the recurrent inputs of Eq. 6 */
    for (int64_t s = 0; s < S; s++) LANES V(g, s) = V(g, s) * V(w->decay, s);
    for (int64_t k = 0; k < R; k++) LANES V(gr, k) = 0;
    if (transposed)
        FN(add_rows)(H, R, gh, wt->w_rec, gr);
    else
        for (int64_t j = 0; j < H; j++)
            for (int64_t k = 0; k < R; k++) LANES V(gr, k) = V(gr, k) + V(gh, j) * V(w->w_rec, k * H + j);
    for (int64_t k = 0; k < R; k++)
        LANES V(g, n->rec[k]) = V(g, n->rec[k]) + V(gr, k) * (V(r, k) * ((REAL)1 - V(r, k)));
}

/* ---------------------------------------------------------------- the scan over sequences and its BPTT */

/* The sequences first .. first + B - 1 of sc (L lanes each) through T steps, from u0 (or rest): each step's state
 * (or NULL) and activation, and what BPTT reads: r, h, y and the state entering the step (or NULL). Where reset is
 * set, the state is zeroed before the step; a sequence not active is zeros. u [S], d [H], z [S] are scratch. */
INLINE void FN(scan)(const int L, const Shape *n, const FN(Weights) *w, const Scan *sc, int64_t first,
                     REAL *u, REAL *d, REAL *z) {
    const int64_t T = n->steps, I = n->inputs, H = n->hidden, S = n->units, R = n->recurrent;
    const REAL *x = sc->x, *u0 = sc->u0;
    REAL *states = sc->states, *act = sc->act, *sr = sc->saved_r, *sh = sc->saved_h, *sy = sc->saved_y;
    REAL *sprev = sc->saved_prev;
    for (int64_t tb = first; tb < first + n->trials; tb++) {
        const int64_t at = tb * T;
        if (sc->active && !sc->active[tb]) {
            REAL *const rows[6] = {states, act, sr, sh, sy, sprev};
            const int64_t width[6] = {S, S, R, H, S, S};
            for (int q = 0; q < 6; q++)
                if (rows[q]) memset(rows[q] + at * width[q] * L, 0, sizeof(REAL) * T * width[q] * L);
            continue;
        }
        for (int64_t s = 0; s < S; s++) LANES V(u, s) = u0 ? V(u0 + tb * S * L, s) : (REAL)0;
        for (int64_t i = at; i < at + T; i++) {
            if (sc->reset && sc->reset[i])
                for (int64_t s = 0; s < S; s++) LANES V(u, s) = 0;
            if (sprev)
                for (int64_t s = 0; s < S; s++) LANES V(sprev + i * S * L, s) = V(u, s);
            FN(step)(L, L, n, w, x + i * I * L, u, sr + i * R * L, sh + i * H * L, sy + i * S * L, d, z);
            if (states)
                for (int64_t s = 0; s < S; s++) LANES V(states + i * S * L, s) = V(u, s);
            for (int64_t s = 0; s < S; s++) LANES V(act + i * S * L, s) = FN(sig)(V(u, s));
        }
    }
}

/* BPTT of FN(scan) with the upstream gradients g_states, g_act (either may be NULL), each sequence from its last
 * step: the parameters' gradients add up in acc over the sequences in order, then over time; g_x and g_u0 (or
 * NULL) get the inputs' and u0's. g [S], gy [S], gh [H], gr [R] are scratch. With one lane, keep_gy and keep_gh
 * (or NULL) get each step's gy and gh in double, a row [S] and [H] a step in the order the steps are taken, for
 * contract_rows. */
INLINE void FN(scan_back)(const int L, const Shape *n, const FN(Weights) *w, const FN(Weights) *wt, const Scan *sc,
                          int64_t first, const FN(Grads) *acc, REAL *g, REAL *gy, REAL *gh, REAL *gr,
                          double *keep_gy, double *keep_gh) {
    const int64_t T = n->steps, I = n->inputs, H = n->hidden, S = n->units, R = n->recurrent;
    const REAL *x = sc->x, *act = sc->act, *g_states = sc->g_states, *g_act = sc->g_act;
    const REAL *sr = sc->saved_r, *sh = sc->saved_h, *sy = sc->saved_y, *sprev = sc->saved_prev;
    REAL *g_x = sc->g_x, *g_u0 = sc->g_u0;
    for (int64_t tb = first; tb < first + n->trials; tb++) {
        const int64_t at = tb * T;
        if (sc->active && !sc->active[tb]) {
            if (g_x) memset(g_x + at * I * L, 0, sizeof(REAL) * T * I * L);
            if (g_u0) memset(g_u0 + tb * S * L, 0, sizeof(REAL) * S * L);
            continue;
        }
        for (int64_t s = 0; s < S; s++) LANES V(g, s) = 0;
        for (int64_t i = at + T - 1; i >= at; i--) {
            for (int64_t s = 0; s < S; s++) LANES {
                REAL gs = V(g, s);
                if (g_states) gs = gs + V(g_states, i * S + s);
                if (g_act) gs = gs + V(g_act, i * S + s) * (V(act, i * S + s) * ((REAL)1 - V(act, i * S + s)));
                V(g, s) = gs;
            }
            FN(step_back)(L, n, w, wt, x + i * I * L, sr + i * R * L, sh + i * H * L, sy + i * S * L,
                          sprev ? sprev + i * S * L : NULL, g, gy, gh, gr, acc, g_x ? g_x + i * I * L : NULL);
            if (keep_gy) { /* one lane */
                for (int64_t s = 0; s < S; s++) keep_gy[s] = (double)gy[s];
                for (int64_t j = 0; j < H; j++) keep_gh[j] = (double)gh[j];
                keep_gy += S, keep_gh += H;
            }
            if (sc->reset && sc->reset[i])
                for (int64_t s = 0; s < S; s++) LANES V(g, s) = 0;
        }
        if (g_u0)
            for (int64_t s = 0; s < S; s++) LANES V(g_u0 + tb * S * L, s) = V(g, s);
    }
}

/* The rows order[m] (m < N) of the [.., P] array a (REAL), in double, one after the other: out [N][P]. */
static void FN(rows_in_order)(const int64_t N, const int64_t *restrict order, const REAL *restrict a,
                              const int64_t P, double *restrict out) {
    for (int64_t m = 0; m < N; m++)
        for (int64_t p = 0; p < P; p++) out[m * P + p] = (double)a[order[m] * P + p];
}

/* out[p][q] += sum over m < N, in order, of a[m][p] b[m][q] (a [N][P], b [N][Q], in double): one weight's
 * gradient as step_back would sum it, step by step, each element's products and sums the same operations in the
 * same order, but the sums held in registers through all the steps, in blocks of 4 rows by 8 columns, and the rest
 * step by step. Defined once for both kernels. */
#ifndef CONTRACT_ROWS
#define CONTRACT_ROWS
typedef double DVec4 __attribute__((vector_size(32), aligned(8)));
static __attribute__((noinline)) void contract_rows(const int64_t N, const double *restrict a, const int64_t P,
                                                    const double *restrict b, const int64_t Q,
                                                    double *restrict out) {
    const int64_t P4 = P - P % 4, Q8 = Q - Q % 8;
    for (int64_t p0 = 0; p0 < P4; p0 += 4)
        for (int64_t q0 = 0; q0 < Q8; q0 += 8) {
            DVec4 acc[4][2];
            for (int u = 0; u < 4; u++)
                for (int v = 0; v < 2; v++) acc[u][v] = *(const DVec4 *)(out + (p0 + u) * Q + q0 + 4 * v);
            for (int64_t m = 0; m < N; m++) {
                const DVec4 b0 = *(const DVec4 *)(b + m * Q + q0), b1 = *(const DVec4 *)(b + m * Q + q0 + 4);
                for (int u = 0; u < 4; u++) {
                    const double av = a[m * P + p0 + u];
                    acc[u][0] = acc[u][0] + av * b0;
                    acc[u][1] = acc[u][1] + av * b1;
                }
            }
            for (int u = 0; u < 4; u++)
                for (int v = 0; v < 2; v++) *(DVec4 *)(out + (p0 + u) * Q + q0 + 4 * v) = acc[u][v];
        }
    if (Q8 == Q && P4 == P) return;
    for (int64_t m = 0; m < N; m++) { /* the rest, step by step (many sums side by side) */
        const double *restrict am = a + m * P, *restrict bm = b + m * Q;
        for (int64_t p = 0; p < P4; p++)
            for (int64_t q = Q8; q < Q; q++) out[p * Q + q] += am[p] * bm[q];
        for (int64_t p = P4; p < P; p++)
            for (int64_t q = 0; q < Q; q++) out[p * Q + q] += am[p] * bm[q];
    }
}
#endif

/* The scan of each learner's B sequences [E, B, T, ...], for autograd (modules/fused.py). */
int FN(scan_forward)(const Shape *n, const Net *net, const Scan *sc) {
    enum { L = 1 };
    REAL *u, *d, *z;
    Arena arena = {0};
    for (int pass = 0; pass < 2; pass++) {
        if (pass == 1 && open_arena(&arena) != KERNEL_OK) return KERNEL_NO_MEMORY;
        u = take(&arena, n->units, sizeof(REAL)), d = take(&arena, n->hidden, sizeof(REAL));
        z = take(&arena, n->units, sizeof(REAL));
    }
    for (int64_t e = 0; e < n->learners; e++) {
        const FN(Weights) w = FN(weights_of)(net, n, e);
        FN(scan)(L, n, &w, sc, e * n->trials, u, d, z);
    }
    free(arena.base);
    return KERNEL_OK;
}

/* Its BPTT: each learner's parameter gradients, summed in double over its sequences, then over time. */
int FN(scan_backward)(const Shape *n, const Net *net, const Scan *sc) {
    enum { L = 1 };
    const int64_t count = param_count(n);
    int64_t size[N_PARAMS];
    param_sizes(n, size);
    const int64_t H = n->hidden, S = n->units, R = n->recurrent;
    const int64_t B = n->trials, T = n->steps, I = n->inputs;
    REAL *g, *gy, *gh, *gr;
    double *acc, *da, *dgh, *dgy, *dx;
    int64_t *order;
    FN(Weights) wt = {0};
    Arena arena = {0};
    for (int pass = 0; pass < 2; pass++) {
        if (pass == 1 && open_arena(&arena) != KERNEL_OK) return KERNEL_NO_MEMORY;
        acc = take(&arena, count, sizeof(double));
        g = take(&arena, S, sizeof(REAL)), gy = take(&arena, S, sizeof(REAL));
        gh = take(&arena, H, sizeof(REAL)), gr = take(&arena, R, sizeof(REAL));
        wt.w_out = take(&arena, H * S, sizeof(REAL)), wt.w_rec = take(&arena, R * H, sizeof(REAL));
        wt.w_in = take(&arena, I * H, sizeof(REAL));
        order = take(&arena, B * T, sizeof(int64_t));
        da = take(&arena, B * T * (H > R ? H : R), sizeof(double)), dgh = take(&arena, B * T * H, sizeof(double));
        dgy = take(&arena, B * T * S, sizeof(double)), dx = take(&arena, B * T * I, sizeof(double));
    }
    int64_t at[N_PARAMS];
    param_starts(n, L, at);
    FN(Grads) a, vectors;
    POINT(a, acc, at);
    vectors = a; /* what step_back sums step by step: all but the three matrices, summed by contract_rows */
    vectors.w_in = vectors.w_rec = vectors.w_out = NULL;
    for (int64_t e = 0; e < n->learners; e++) {
        const FN(Weights) w = FN(weights_of)(net, n, e), out = FN(weights_of)(&sc->grad, n, e);
        memset(acc, 0, sizeof(double) * count);
        for (int64_t j = 0; j < H; j++) /* w_out, w_rec and w_in transposed, for step_back's products */
            for (int64_t s = 0; s < S; s++) wt.w_out[s * H + j] = w.w_out[j * S + s];
        for (int64_t k = 0; k < R; k++)
            for (int64_t j = 0; j < H; j++) wt.w_rec[j * R + k] = w.w_rec[k * H + j];
        for (int64_t c = 0; c < I; c++)
            for (int64_t j = 0; j < H; j++) wt.w_in[j * I + c] = w.w_in[c * H + j];
        FN(scan_back)(L, n, &w, &wt, sc, e * B, &vectors, g, gy, gh, gr, dgy, dgh);
        int64_t N = 0; /* the steps in scan_back's order: the active sequences in order, each from its end */
        for (int64_t tb = e * B; tb < (e + 1) * B; tb++)
            if (!sc->active || sc->active[tb])
                for (int64_t i = tb * T + T - 1; i >= tb * T; i--) order[N++] = i;
        FN(rows_in_order)(N, order, sc->saved_h, H, da), contract_rows(N, da, H, dgy, S, a.w_out);
        FN(rows_in_order)(N, order, sc->saved_r, R, da), contract_rows(N, da, R, dgh, H, a.w_rec);
        FN(rows_in_order)(N, order, sc->x, I, dx), contract_rows(N, dx, I, dgh, H, a.w_in);
        for (int q = 0; q < N_PARAMS; q++) COPY_LANE(size[q], out.p[q], 1, 0, a.p[q], 1, 0);
    }
    free(arena.base);
    return KERNEL_OK;
}

/* ---------------------------------------------------------------- one update's training */

/* What training a group of L learners side by side works on, lane-major: lane l is learner g0 + l. */
typedef struct {
    FN(Weights) w, m, v;                    /* the parameters, and the five weights' Adam moments */
    FN(Grads) grad;                         /* the five weights' gradients */
    REAL *ob, *nob, *ur, *rw, *mk, *v0;     /* the trials [M T][..]; mk: 1 on a valid step; v0 or NULL */
    REAL *phi, *kk, *inv;                   /* [1]: phi, dt / tau_value, 1 / valid steps */
    double *count, *stats;                  /* [1] valid steps; [5]: the three losses, sum r_hat, max V */
    REAL *sr, *sh, *sy, *act, *g_act, *td;  /* each step's r, h, y, activations, their gradients, r_hat */
    REAL *u, *d, *z, *g, *gy, *gh, *gr;     /* one step's scratch */
} FN(Work);

static void FN(take_work)(Arena *a, FN(Work) *wk, const Shape *n, const Train *tr, int L) {
    const int64_t MT = n->trials * n->steps, H = n->hidden, S = n->units, R = n->recurrent;
    const int64_t params = param_count(n) * L;
    int64_t at[N_PARAMS];
    param_starts(n, L, at);
    REAL *w = take(a, params, sizeof(REAL)), *m = take(a, params, sizeof(REAL)), *v = take(a, params, sizeof(REAL));
    double *grad = take(a, params, sizeof(double));
    POINT(wk->w, w, at);
    POINT(wk->m, m, at);
    POINT(wk->v, v, at);
    POINT(wk->grad, grad, at);
    wk->ob = take(a, MT * n->inputs * L, sizeof(REAL)), wk->nob = take(a, MT * tr->predicted * L, sizeof(REAL));
    wk->ur = take(a, MT * L, sizeof(REAL)), wk->rw = take(a, MT * L, sizeof(REAL));
    wk->mk = take(a, MT * L, sizeof(REAL)), wk->v0 = tr->value0 ? take(a, MT * L, sizeof(REAL)) : NULL;
    wk->phi = take(a, L, sizeof(REAL)), wk->kk = take(a, L, sizeof(REAL)), wk->inv = take(a, L, sizeof(REAL));
    wk->count = take(a, L, sizeof(double)), wk->stats = take(a, 5 * L, sizeof(double));
    wk->sr = take(a, MT * R * L, sizeof(REAL)), wk->sh = take(a, MT * H * L, sizeof(REAL));
    wk->sy = take(a, MT * S * L, sizeof(REAL)), wk->act = take(a, MT * S * L, sizeof(REAL));
    wk->g_act = take(a, MT * S * L, sizeof(REAL)), wk->td = take(a, MT * L, sizeof(REAL));
    wk->u = take(a, S * L, sizeof(REAL)), wk->d = take(a, H * L, sizeof(REAL)), wk->z = take(a, S * L, sizeof(REAL));
    wk->g = take(a, S * L, sizeof(REAL)), wk->gy = take(a, S * L, sizeof(REAL));
    wk->gh = take(a, H * L, sizeof(REAL)), wk->gr = take(a, R * L, sizeof(REAL));
}

/* Learner e into lane l (a lane past the last learner, live 0, repeats learner e with no valid step). */
static void FN(gather)(int L, int l, int64_t e, int live, const Shape *n, const Net *net, const Train *tr,
                       const FN(Work) *wk) {
    const int64_t MT = n->trials * n->steps, I = n->inputs, P = tr->predicted, at = e * MT;
    int64_t size[N_PARAMS];
    param_sizes(n, size);
    const FN(Weights) w = FN(weights_of)(net, n, e), m = FN(weights_of)(&tr->moment1, n, e);
    const FN(Weights) v = FN(weights_of)(&tr->moment2, n, e);
    for (int q = 0; q < N_PARAMS; q++) COPY_LANE(size[q], wk->w.p[q], L, l, w.p[q], 1, 0);
    for (int q = 0; q < N_WEIGHTS; q++) {
        COPY_LANE(size[q], wk->m.p[q], L, l, m.p[q], 1, 0);
        COPY_LANE(size[q], wk->v.p[q], L, l, v.p[q], 1, 0);
    }
    V(wk->phi, 0) = ((const REAL *)tr->phi)[e];
    V(wk->kk, 0) = (REAL)tr->dt / ((const REAL *)tr->tau_value)[e];
    V(wk->count, 0) = 0.0;
    for (int64_t i = 0; i < MT; i++) {
        const int on = live && tr->mask[at + i];
        V(wk->mk, i) = on ? (REAL)1 : (REAL)0;
        if (on) V(wk->count, 0) += 1.0;
        COPY_LANE(I, wk->ob + i * I * L, L, l, (const REAL *)tr->obs + (at + i) * I, 1, 0);
        COPY_LANE(P, wk->nob + i * P * L, L, l, (const REAL *)tr->next_obs + (at + i) * P, 1, 0);
        V(wk->ur, i) = ((const REAL *)tr->u_real)[at + i];
        V(wk->rw, i) = ((const REAL *)tr->reward)[at + i];
        if (wk->v0) V(wk->v0, i) = ((const REAL *)tr->value0)[at + i];
    }
    V(wk->inv, 0) = (REAL)(1.0 / (V(wk->count, 0) > 1.0 ? V(wk->count, 0) : 1.0));
}

/* Lane l back into learner e: the five weights and their moments. */
static void FN(scatter)(int L, int l, int64_t e, const Shape *n, const Net *net, const Train *tr,
                        const FN(Work) *wk) {
    int64_t size[N_PARAMS];
    param_sizes(n, size);
    const FN(Weights) w = FN(weights_of)(net, n, e), m = FN(weights_of)(&tr->moment1, n, e);
    const FN(Weights) v = FN(weights_of)(&tr->moment2, n, e);
    for (int q = 0; q < N_WEIGHTS; q++) {
        COPY_LANE(size[q], w.p[q], 1, 0, wk->w.p[q], L, l);
        COPY_LANE(size[q], m.p[q], 1, 0, wk->m.p[q], L, l);
        COPY_LANE(size[q], v.p[q], 1, 0, wk->v.p[q], L, l);
    }
}

/* Eq. 5's TD error r_hat on the values (the network's, or value0's), Eq. 12's target V + r_hat and Eq. 13's gate
 * sigma(phi r_hat): the gradients of the three losses, each a mean over the lane's valid steps, with respect to
 * the activations; and the losses, the sum of r_hat and the largest V. With td_lambda > 0 the TD(lambda)
 * advantage A[t] = r_hat[t] + (1 - dt/tau_value) td_lambda A[t+1] (0 past a trial's end) stands for r_hat. */
INLINE void FN(loss)(const int L, const Shape *n, const Train *tr, const FN(Work) *wk) {
    const int64_t T = n->steps, MT = n->trials * T, S = n->units, P = tr->predicted;
    const int64_t pi = tr->prediction_unit, vi = tr->value_unit, ai = tr->action_unit;
    const REAL c_pred = (REAL)tr->prediction_coeff, c_value = (REAL)tr->value_coeff, c_action = (REAL)tr->action_coeff;
    const REAL *act = wk->act, *mk = wk->mk, *v0 = wk->v0;
    REAL *g_act = wk->g_act, *td = wk->td;
    double *stats = wk->stats;
    for (int64_t i = 0; i < MT; i++) {
        const int last = i % T == T - 1;
        LANES {
            const REAL m = V(mk, i);
            const REAL v = (v0 ? V(v0, i) : V(act, i * S + vi)) * m;
            const REAL vn = last ? (REAL)0 : (v0 ? V(v0, i + 1) : V(act, (i + 1) * S + vi)) * V(mk, i + 1);
            V(td, i) = (((REAL)1 - V(wk->kk, 0)) * vn + V(wk->kk, 0) * V(wk->rw, i) * m - v) * m;
        }
    }
    if (tr->td_lambda != 0.0) {
        for (int64_t i = MT - 1; i >= 0; i--) {
            if (i % T == T - 1) continue; /* a trial's last step: nothing comes after it */
            LANES {
                const REAL decay = ((REAL)1 - V(wk->kk, 0)) * (REAL)tr->td_lambda;
                V(td, i) = (V(td, i) + decay * V(td, i + 1)) * V(mk, i);
            }
        }
    }
    LANES {
        for (int q = 0; q < 4; q++) V(stats, q) = 0;
        V(stats, 4) = -INFINITY;
    }
    for (int64_t i = 0; i < MT; i++) {
        for (int64_t s = 0; s < S; s++) LANES V(g_act, i * S + s) = 0;
        LANES {
            if (V(mk, i) == 0) continue;
            const REAL v = V(act, i * S + vi), inv = V(wk->inv, 0);
            const REAL dv = v - ((v0 ? V(v0, i) : v) + V(td, i));
            const REAL gate = (REAL)1 / ((REAL)1 + FN(exp)(-(V(wk->phi, 0) * V(td, i))));
            const REAL du = V(act, i * S + ai) - V(wk->ur, i);
            V(stats, 1) += 0.5 * (double)dv * (double)dv;
            V(stats, 2) += 0.5 * (double)gate * (double)du * (double)du;
            V(g_act, i * S + vi) += c_value * dv * inv;
            V(g_act, i * S + ai) += c_action * gate * du * inv;
            for (int64_t q = 0; pi >= 0 && q < P; q++) {
                const REAL dp = V(act, i * S + pi + q) - V(wk->nob, i * P + q);
                V(stats, 0) += 0.5 * (double)dp * (double)dp;
                V(g_act, i * S + pi + q) += c_pred * dp * inv;
            }
            V(stats, 3) += V(td, i);
            if (v > V(stats, 4)) V(stats, 4) = v;
        }
    }
}

/* torch.optim.Adam's update (no weight decay) of the five weights from their gradients, at step `step`. */
static void FN(adam)(const Train *tr, const FN(Work) *wk, double step) {
    const int64_t count = wk->w.decay - wk->w.w_in; /* the five weights of every lane, one after the other */
    const double bc1 = 1.0 - pow(tr->beta1, step), bc2s = sqrt(1.0 - pow(tr->beta2, step));
    const REAL step_size = (REAL)(tr->lr / bc1), rb2s = (REAL)bc2s, eps = (REAL)tr->eps;
    const REAL omb1 = (REAL)(1.0 - tr->beta1), b2 = (REAL)tr->beta2, omb2 = (REAL)(1.0 - tr->beta2);
    REAL *w = wk->w.w_in, *m = wk->m.w_in, *v = wk->v.w_in;
    const double *g = wk->grad.w_in;
    for (int64_t c = 0; c < count; c++) {
        const REAL gq = (REAL)g[c];
        m[c] = m[c] + omb1 * (gq - m[c]);
        v[c] = v[c] * b2 + omb2 * (gq * gq);
        const REAL denom = SQRT(v[c]) / rb2s + eps;
        w[c] = w[c] - step_size * (m[c] / denom);
    }
}

/* The epochs of every learner, L at a time side by side. */
INLINE int FN(train)(const int L, const Shape *n, const Net *net, const Train *tr) {
    const int64_t E = n->learners;
    FN(Work) wk;
    Arena arena = {0};
    for (int pass = 0; pass < 2; pass++) {
        if (pass == 1 && open_arena(&arena) != KERNEL_OK) return KERNEL_NO_MEMORY;
        FN(take_work)(&arena, &wk, n, tr, L);
    }
    /* the group's trials as sequences from rest; the leak's gradients are not needed (it is not trained here) */
    const Scan trials = {.x = wk.ob, .act = wk.act, .saved_r = wk.sr, .saved_h = wk.sh, .saved_y = wk.sy,
                         .g_act = wk.g_act};
    const FN(Grads) acc = {.w_in = wk.grad.w_in, .w_rec = wk.grad.w_rec, .b_h = wk.grad.b_h, .w_out = wk.grad.w_out,
                           .b_out = wk.grad.b_out};
    for (int64_t g0 = 0; g0 < E; g0 += L) {
        LANES FN(gather)(L, l, g0 + l < E ? g0 + l : g0, g0 + l < E, n, net, tr, &wk);
        for (int64_t ep = 0; ep < tr->epochs; ep++) {
            FN(scan)(L, n, &wk.w, &trials, 0, wk.u, wk.d, wk.z);
            FN(loss)(L, n, tr, &wk);
            memset(acc.w_in, 0, sizeof(double) * (wk.grad.decay - wk.grad.w_in));
            FN(scan_back)(L, n, &wk.w, NULL, &trials, 0, &acc, wk.g, wk.gy, wk.gh, wk.gr, NULL, NULL);
            FN(adam)(tr, &wk, tr->step0 + (double)ep + 1.0);
        }
        for (int l = 0; l < L && g0 + l < E; l++) {
            double *out = tr->out + (g0 + l) * 6;
            for (int q = 0; q < 3; q++) out[q] = V(wk.stats, q) / (V(wk.count, 0) > 1.0 ? V(wk.count, 0) : 1.0);
            out[3] = V(wk.stats, 3), out[4] = V(wk.count, 0), out[5] = V(wk.stats, 4);
            FN(scatter)(L, l, g0 + l, n, net, tr, &wk);
        }
    }
    free(arena.base);
    return KERNEL_OK;
}

/* `epochs` steps of Adam on CTRNNActorCriticLoss (Eqs. 5, 12, 13) for each learner: the forward scan over its
 * trials, the loss's gradients, BPTT, Adam; `lanes` train_lanes learners side by side, or 1. */
int FN(train_epochs)(const Shape *n, const Net *net, const Train *tr, int64_t lanes) {
    return lanes == TRAIN_LANES ? FN(train)(TRAIN_LANES, n, net, tr) : FN(train)(1, n, net, tr);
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

/* Elementwise logistic sigmoid, the same code for every element. */
void FN(sigmoid)(int64_t n, const REAL *x, REAL *out) {
    for (int64_t i = 0; i < n; i++) out[i] = FN(sig)(x[i]);
}

#undef REAL
#undef FN
#undef SQRT
#endif
