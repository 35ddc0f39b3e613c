/* Whole-rollout kernel of the monoforce contact engine: forward and hand-derived reverse pass.
 *
 * The model is exactly the one of monoforce/physics/engine.py with method="euler",
 * interpolation="bilinear" or "cliff" (the height at remapped cell offsets, cliff_coords below),
 * normal_model="normal" (docs/physics.md has the formulas):
 *
 *   per point i:  r = R pb_i, q = x_c + r, q' = v_c + w x r
 *                 bilinear h, k, d, mu of the 4 corners of q's cell (edge-replicated outside),
 *                 analytic slopes hx, hy (zero where the lookup is clamped),
 *                 analytic stiffness slopes kx, ky (likewise),
 *                 phi = h - q_z (vertical penetration), L = sqrt(1 + hx^2 + hy^2), n = (-hx, -hy, 1) / L,
 *                 N = m_i L relu(k phi - d (q'.n)) [phi > 0]   (spring = -grad of 1/2 m k phi^2 along n),
 *                 e_i = R d_i (the point's drive direction: its belt's pushing direction),
 *                 slip = u_i (e_i - (e_i.n) n) - (q' - (q'.n) n),
 *                 f = N n + mu N tanh(|slip|_eps / (2 v_s)) slip / |slip|_eps - 1/2 m phi^2 (kx, ky, 0) [phi > 0]
 *   per rollout:  F = sum f - M g e_z, tau = sum r x f,
 *                 J wdot_b = R^T tau - w_b x J w_b,
 *                 v_c += dt F / M, w += dt R wdot_b, x_c += dt v_c, R = exp(dt w) R.
 *
 * Written as plain C (no torch headers: it compiles in about a second) and called through ctypes
 * by monoforce/physics/kernel.py. REAL is float or double; the file is compiled once per type.
 * Parallel over rollouts with pthreads (each rollout's whole horizon is one thread's serial loop,
 * so its state stays in registers and the map rows it touches stay in cache).
 *
 * Points not in contact contribute nothing to the forces nor to any gradient (N = 0 makes every
 * term of the force's vector-Jacobian product vanish), so the reverse pass visits only the points
 * that were in contact.
 */
#include <tgmath.h> /* sqrt, sin, ... of the REAL type */
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifndef REAL
#define REAL double
#endif
#ifndef SUFFIX
#define SUFFIX f64
#endif
#define CAT2(a, b) a##_##b
#define CAT(a, b) CAT2(a, b)
#define NAME(x) CAT(x, SUFFIX)

typedef REAL real;

/* Arguments, mirrored by kernel.py's ctypes Structure (same field order: tests/test_physics_kernel.py
 * compares the two). The model's constants (gravity, the slip regularization) arrive here from
 * monoforce/physics/constants.py, their one definition. */
typedef struct {
    int64_t R, T, N, C, S, K, Bw, nthreads, substeps;
    int64_t want_table, want_ctrl, want_params;
    double res, dt, vs, mass, gravity, slip_eps;
    const void *table;  /* [Bw S S, 4]: h, k, d, mu per node (row b S^2 + i S + j); with cliff, followed by
                         * [Bw S S, 2] the ramp widths w_x, w_y of each cell (row of its 00 node) */
    const void *ctrl;   /* [R, T, C] controls */
    const void *A;      /* [C, N] drive matrix: u_i = sum_c ctrl_c A[c, i] */
    const void *xc0, *vc0, *R0, *w0; /* [R, 3], [R, 3], [R, 9], [R, 3] CoG state at t = 0 */
    const void *pb;     /* [N, 3] points relative to the CoG, body axes */
    const void *m_pts;  /* [N] point masses */
    const void *J, *Jinv; /* [9] inertia about the CoG and its inverse (body axes) */
    void *X, *V, *Rt, *W; /* [R, T, 3|9] states after each step (forward output, backward input) */
    const void *gX, *gV, *gR, *gW; /* [R, T, 3|9] cotangents of those (backward) */
    void *g_table;      /* same layout as table */
    void *g_ctrl;       /* [R, T, C] */
    void *g_xc0, *g_vc0, *g_R0, *g_w0; /* [R, 3|9] */
    void *g_pb, *g_m_pts, *g_mass, *g_J, *g_Jinv; /* [N, 3], [N], [1], [9], [9] */
    void *Ft;           /* [R, T, 3] sum of the terrain forces on all points during (the last sub-step of) step k */
    const void *gFt;    /* [R, T, 3] its cotangent, or NULL */
    /* pb block of rollout r at step k: pb + (r pb_rs + k pb_ts) N 3 (both 0: one shared [N, 3];
     * flippers: [R, N, 3] constant or [R, T, N, 3] per step); g_pb has the same layout */
    int64_t pb_rs, pb_ts;
    const void *db;     /* drive directions (body axes), same layout as pb */
    void *g_db;         /* their cotangents, same layout as g_pb */
    int64_t stick;      /* static friction: a bristle deflection per contact point (friction_model='stick') */
    void *Z;            /* [R, T, N, 3] bristles at the start of each step (forward writes, reverse reads), or NULL */
    /* penetrable layer (physics/layer.py; forward pass only): [layer_Bw S S, 4] node rows top, support,
     * stiffness, drag on the terrain's grid, or NULL */
    const void *layer;
    int64_t layer_Bw;
    double layer_max_lift, layer_floor, layer_min_thickness;
    /* interpolation='cliff' (physics/contact.py cliff_widths, cliff_coords; constants.py CLIFF_*): 0 = bilinear */
    int64_t cliff;
    double cliff_round;
    /* static friction carried between calls: [R, N, 3] bristles at the start (NULL: relaxed) and after the
     * last step (NULL: not wanted); the reverse pass gives the start ones no cotangent */
    const void *Z0;
    void *ZT;
} mf_args;

typedef struct {
    real xc[3], vc[3], R[9], w[3];
} state_t;

/* ------------------------------------------------------------------ small linear algebra */
static inline void cross(const real *a, const real *b, real *c) {
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}
static inline void matvec(const real *M, const real *v, real *o) { /* o = M v */
    for (int a = 0; a < 3; a++) o[a] = M[3 * a] * v[0] + M[3 * a + 1] * v[1] + M[3 * a + 2] * v[2];
}
static inline void matTvec(const real *M, const real *v, real *o) { /* o = M^T v */
    for (int a = 0; a < 3; a++) o[a] = M[a] * v[0] + M[3 + a] * v[1] + M[6 + a] * v[2];
}

/* Rodrigues: E = I + a K + b K^2, as geometry.exp_so3 (Taylor below theta^2 = 1e-8). */
typedef struct {
    real phi[3], K[9], K2[9], a, b, x;
    int small;
} expmap_t;

static void expmap(const real *phi, expmap_t *e, real *E) {
    real x = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2];
    e->x = x;
    e->small = x < 1e-8;
    if (e->small) {
        e->a = 1.0 - x / 6.0;
        e->b = 0.5 - x / 24.0;
    } else {
        real th = sqrt(x);
        e->a = sin(th) / th;
        e->b = (1.0 - cos(th)) / x;
    }
    real *K = e->K;
    K[0] = 0; K[1] = -phi[2]; K[2] = phi[1];
    K[3] = phi[2]; K[4] = 0; K[5] = -phi[0];
    K[6] = -phi[1]; K[7] = phi[0]; K[8] = 0;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            e->K2[3 * i + j] = K[3 * i] * K[j] + K[3 * i + 1] * K[3 + j] + K[3 * i + 2] * K[6 + j];
    for (int i = 0; i < 9; i++) E[i] = e->a * K[i] + e->b * e->K2[i];
    E[0] += 1; E[4] += 1; E[8] += 1;
    memcpy(e->phi, phi, sizeof(e->phi));
}

/* Vector-Jacobian product of expmap: gE [9] -> gphi [3]. */
static void expmap_vjp(const expmap_t *e, const real *gE, real *gphi) {
    const real *K = e->K;
    real ga = 0, gb = 0, gK[9];
    for (int i = 0; i < 9; i++) {
        ga += gE[i] * K[i];
        gb += gE[i] * e->K2[i];
    }
    /* d(K K) : gE -> gE K^T + K^T gE */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            real s = 0;
            for (int l = 0; l < 3; l++) s += gE[3 * i + l] * K[3 * j + l] + K[3 * l + i] * gE[3 * l + j];
            gK[3 * i + j] = e->a * gE[3 * i + j] + e->b * s;
        }
    gphi[0] = gK[7] - gK[5];
    gphi[1] = gK[2] - gK[6];
    gphi[2] = gK[3] - gK[1];
    real x = e->x, da, db;
    if (e->small) {
        da = -1.0 / 6.0;
        db = -1.0 / 24.0;
    } else if (x < 1e-4) { /* series: the closed forms cancel catastrophically here */
        da = -1.0 / 6.0 + x / 60.0 - x * x / 1680.0;
        db = -1.0 / 24.0 + x / 360.0 - x * x / 13440.0;
    } else {
        real th = sqrt(x);
        da = (cos(th) - e->a) / (2.0 * x);
        db = (0.5 * e->a - e->b) / x;
    }
    real s = 2.0 * (ga * da + gb * db);
    for (int i = 0; i < 3; i++) gphi[i] += s * e->phi[i];
}

/* ------------------------------------------------------------------ per-thread context */
typedef struct {
    const mf_args *p;
    int64_t r0, r1;        /* rollouts [r0, r1) */
    real *g_table;         /* where this thread accumulates the map gradient */
    real *g_pb, *g_m_pts;  /* [N, 3], [N] private */
    real g_mass, g_J[9], g_Jinv[9];
    /* scratch [N] */
    real *rx, *ry, *rz, *fa, *fb, *dh;
    real *cA, *cB, *csA, *csB; /* interpolation='cliff': the height's cell coordinates and their slopes */
    real *px, *py, *pz;    /* the body points, structure of arrays */
    real *dx, *dy, *dz;    /* their drive directions */
    real *g_db;            /* [N, 3] private */
    real *z, *zn;          /* [N, 3] bristle deflections before / after the (sub-)step (stick friction) */
    real *gz, *gz2;        /* [N, 3] cotangents of the bristles after / before the (sub-)step */
    real *zsub;            /* [substeps, N, 3] sub-step start bristles (reverse) */
    real *u, *gu;          /* [N] track speeds of the step and their cotangents */
    const real *layer;     /* this rollout's penetrable-layer node rows, or NULL */
    const real *cw;        /* interpolation='cliff': this rollout's ramp widths [S S, 2] */
    real *gcw;             /* and where their cotangents accumulate (reverse), or NULL */
    int *base, *flags, *contact;
    state_t *sub;          /* [substeps] sub-step start states (backward) */
} worker_t;

typedef struct {
    real F[3], Ftot[3], tau[3]; /* terrain force; terrain + layer force; their torque about the CoG */
    int ncontact;
} forces_t;

/* One axis of the cliff coordinates: T(u) = the rounded clamp of u = (t - 1/2) / w + 1/2 (parabolic shoulders
 * over u in +-e and 1 +- e, e = min(rounding / res, (1 - w) / 2) / w; physics/contact.py rounded_clamp), its
 * slope s = dT/dt, and the partial derivatives the reverse pass needs. w = 1: T = t, s = 1. */
typedef struct {
    real w, T, s, Tu, Tuu, Te, Tue, dudw, dedw;
} remap_t;

static inline void cliff_remap(const mf_args *p, real t, real w, remap_t *r) {
    r->w = w;
    r->Tuu = r->Te = r->Tue = r->dudw = r->dedw = 0;
    if (w >= 1) {
        r->T = t; r->Tu = 1; r->s = 1;
        return;
    }
    const real u = (t - (real)0.5) / w + (real)0.5, d0 = p->cliff_round / p->res, half = (real)0.5 * (1 - w);
    const real e = (d0 < half ? d0 : half) / w;
    r->dudw = -(t - (real)0.5) / (w * w);
    r->dedw = d0 < half ? -d0 / (w * w) : -1 / (2 * w * w);
    if (u <= -e) {
        r->T = 0; r->Tu = 0;
    } else if (u < e) {
        const real pp = (u + e) / (2 * e);
        r->T = e * pp * pp; r->Tu = pp; r->Tuu = 1 / (2 * e); r->Te = pp * (1 - pp); r->Tue = -u / (2 * e * e);
    } else if (u <= 1 - e) {
        r->T = u; r->Tu = 1;
    } else if (u < 1 + e) {
        const real qq = (1 + e - u) / (2 * e);
        r->T = 1 - e * qq * qq; r->Tu = qq; r->Tuu = -1 / (2 * e); r->Te = -qq * (1 - qq);
        r->Tue = -(1 - u) / (2 * e * e);
    } else {
        r->T = 1; r->Tu = 0;
    }
    r->s = r->Tu / w;
}

/* Cliff coordinates (A, B) of a point at offsets (a, b) in a cell of ramp widths cw[0], cw[1] (computed
 * once per call from the map by physics/contact.py cliff_widths), with their slopes and derivatives in rx, ry. */
static inline void cliff_coords(const mf_args *p, const real *cw, real a, real b, remap_t *rx, remap_t *ry) {
    cliff_remap(p, a, cw[0], rx);
    cliff_remap(p, b, cw[1], ry);
}

/* Reverse of one axis of the cliff coordinates, T = remap(t, w) and its slope s = T_u / w, for a narrowed face
 * (w < 1) with cotangents gT and gs: adds s's dependence on t to *gt (T's, gT s, the caller adds) and returns
 * the cotangent of w. */
static inline real remap_vjp(const remap_t *r, real gT, real gs, real *gt) {
    const real w = r->w;
    *gt += gs * r->Tuu / (w * w);
    return gT * (r->Tu * r->dudw + r->Te * r->dedw) +
           gs * ((r->Tuu * r->dudw + r->Tue * r->dedw) / w - r->Tu / (w * w));
}

/* Phase 1 of the forces, over all points: lever arms r = R pb, grid cell and offsets, penetration
 * of the bilinear height. Separate function with restrict arguments, branch-free, structure of
 * arrays: the compiler vectorizes it (with gathers for the four corner heights). */
static void locate_points(int N, int S, real inv_res, real off, real top, const real *Rm, const real *xc,
                          const real *restrict px, const real *restrict py, const real *restrict pz,
                          const real *restrict tb, real *restrict rxa, real *restrict rya, real *restrict rza,
                          real *restrict fa, real *restrict fb, real *restrict dha, int *restrict basea,
                          int *restrict flags) {
    const real R0 = Rm[0], R1 = Rm[1], R2 = Rm[2], R3 = Rm[3], R4 = Rm[4], R5 = Rm[5], R6 = Rm[6], R7 = Rm[7];
    const real R8 = Rm[8], x0 = xc[0], x1 = xc[1], x2 = xc[2];
    for (int i = 0; i < N; i++) {
        real rx = R0 * px[i] + R1 * py[i] + R2 * pz[i];
        real ry = R3 * px[i] + R4 * py[i] + R5 * pz[i];
        real rz = R6 * px[i] + R7 * py[i] + R8 * pz[i];
        real fi = (x0 + rx) * inv_res + off, fj = (x1 + ry) * inv_res + off;
        real ci = fi < 0 ? 0 : (fi > top ? top : fi), cj = fj < 0 ? 0 : (fj > top ? top : fj);
        int i0 = (int)ci, j0 = (int)cj;
        /* integer clamp too: a NaN coordinate converts to INT_MIN; it must never index outside */
        i0 = i0 < 0 ? 0 : (i0 > S - 2 ? S - 2 : i0);
        j0 = j0 < 0 ? 0 : (j0 > S - 2 ? S - 2 : j0);
        real a = ci - i0, b = cj - j0;
        int n00 = 4 * (i0 * S + j0);
        real h = (1 - a) * (1 - b) * tb[n00] + a * (1 - b) * tb[n00 + 4 * S] + (1 - a) * b * tb[n00 + 4] +
                 a * b * tb[n00 + 4 * S + 4];
        rxa[i] = rx; rya[i] = ry; rza[i] = rz;
        fa[i] = a; fb[i] = b; basea[i] = n00;
        dha[i] = h - (x2 + rz);
        flags[i] = ((fi >= 0) & (fi <= top)) | (((fj >= 0) & (fj <= top)) << 1); /* inside the nodes: slopes */
    }
}

/* interpolation='cliff': the penetrations of locate_points at the cliff height instead of the bilinear one
 * (they differ only in cells with a face, cw < 1; a separate loop keeps locate_points vectorizable), and each
 * point's cliff coordinates and their slopes cA, cB, csA, csB for contact_normal. */
static void cliff_penetration(const mf_args *p, int N, int S, const real *tb, const real *cw, const real *fa,
                              const real *fb, const int *basea, real *dha, real *cA, real *cB, real *csA, real *csB) {
    for (int i = 0; i < N; i++) {
        const int n00 = basea[i];
        const real *w = cw + n00 / 2;
        if (w[0] >= 1 && w[1] >= 1) { /* no face in this cell: the bilinear surface */
            cA[i] = fa[i]; cB[i] = fb[i]; csA[i] = 1; csB[i] = 1;
            continue;
        }
        remap_t ra, rb;
        cliff_coords(p, w, fa[i], fb[i], &ra, &rb);
        cA[i] = ra.T; cB[i] = rb.T; csA[i] = ra.s; csB[i] = rb.s;
        const real h00 = tb[n00], h10 = tb[n00 + 4 * S], h01 = tb[n00 + 4], h11 = tb[n00 + 4 * S + 4];
        const real a = fa[i], b = fb[i], A = ra.T, B = rb.T;
        const real hb = (1 - a) * (1 - b) * h00 + a * (1 - b) * h10 + (1 - a) * b * h01 + a * b * h11;
        const real hc = (1 - A) * (1 - B) * h00 + A * (1 - B) * h10 + (1 - A) * B * h01 + A * B * h11;
        dha[i] += hc - hb;
    }
}

/* One point below the surface: its lookup, normal and penetration, and its force. The forward and
 * the reverse pass both compute a point through these two functions (one model, written once). */
typedef struct {
    int i;
    int64_t n00;
    const real *v00, *v10, *v01, *v11; /* corner rows: h, k, d, mu */
    real a, b, sx, sy, dh, w00, w10, w01, w11, kk, dd, mu, hx, hy, kx, ky, L, nz, n[3], r[3], qd[3], vn, Nraw;
    real A, B, sA, sB; /* the height's cliff coordinates and their slopes (a, b, 1, 1 without the option) */
    real Nm, gk, en, tv[3], slip[3], smag, th, G, ft, f[3];
    real zin[3], zn_dot, T[3], size, cap, fv[3], zn[3]; /* stick friction: bristle in, trial force, out */
    real z2n, kept; /* stick friction: the stretched bristle's length, the length kept when it yields */
    int elastic;    /* it yields to the friction force's elastic deflection (else to its stretched length) */
    int push; /* Nraw > 0: the normal load (and the friction) act */
    int slide; /* stick friction: the trial force left the friction circle */
} contact_t;

/* Lookup, normal, penetration and normal-force magnitude of point i (dh = phi > 0); returns whether it
 * feels any force (a load, or the stiffness-gradient term) or, when the map's gradient is wanted, may
 * have one. */
static inline __attribute__((always_inline)) int contact_normal(const mf_args *p, const real *tab,
                                                                const state_t *s, const worker_t *wk, int i,
                                                                contact_t *q, const int cliff) {
    const int64_t S = p->S;
    const real inv_res = 1.0 / p->res;
    q->i = i;
    q->sx = (wk->flags[i] & 1) ? inv_res : 0;
    q->sy = (wk->flags[i] & 2) ? inv_res : 0;
    real a = q->a = wk->fa[i], b = q->b = wk->fb[i];
    q->dh = wk->dh[i];
    q->n00 = wk->base[i];
    const real *v00 = q->v00 = tab + q->n00, *v10 = q->v10 = v00 + 4 * S, *v01 = q->v01 = v00 + 4;
    const real *v11 = q->v11 = v00 + 4 * S + 4;
    real w00 = q->w00 = (1 - a) * (1 - b), w10 = q->w10 = a * (1 - b), w01 = q->w01 = (1 - a) * b;
    real w11 = q->w11 = a * b;
    q->kk = w00 * v00[1] + w10 * v10[1] + w01 * v01[1] + w11 * v11[1];
    q->dd = w00 * v00[2] + w10 * v10[2] + w01 * v01[2] + w11 * v11[2];
    q->mu = w00 * v00[3] + w10 * v10[3] + w01 * v01[3] + w11 * v11[3];
    /* locals, stored into q only after the corner rows are read: a store of the same type would make the
     * compiler reload them */
    real A = a, B = b, sA = 1, sB = 1;
    if (cliff) {
        A = wk->cA[i]; B = wk->cB[i]; sA = wk->csA[i]; sB = wk->csB[i];
    }
    real hx = ((v10[0] - v00[0]) * (1 - B) + (v11[0] - v01[0]) * B) * (q->sx * sA);
    real hy = ((v01[0] - v00[0]) * (1 - A) + (v11[0] - v10[0]) * A) * (q->sy * sB);
    real kx = ((v10[1] - v00[1]) * (1 - b) + (v11[1] - v01[1]) * b) * q->sx;
    real ky = ((v01[1] - v00[1]) * (1 - a) + (v11[1] - v10[1]) * a) * q->sy;
    q->hx = hx; q->hy = hy; q->kx = kx; q->ky = ky;
    q->A = A; q->B = B; q->sA = sA; q->sB = sB;
    real L = q->L = sqrt(1.0 + hx * hx + hy * hy);
    real nz = q->nz = 1.0 / L;
    q->n[0] = -hx * nz; q->n[1] = -hy * nz; q->n[2] = nz;
    q->r[0] = wk->rx[i]; q->r[1] = wk->ry[i]; q->r[2] = wk->rz[i];
    cross(s->w, q->r, q->qd);
    for (int l = 0; l < 3; l++) q->qd[l] += s->vc[l];
    q->vn = q->qd[0] * q->n[0] + q->qd[1] * q->n[1] + q->qd[2] * q->n[2];
    q->Nraw = L * (q->kk * q->dh - q->dd * q->vn);
    q->push = q->Nraw > 0;
    /* a penetrating point that does not push feels only -1/2 m phi^2 grad k: nothing on a uniform stiffness
     * map, but that term's gradient w.r.t. the stiffness nodes is not zero (the reverse pass needs it) */
    return q->push || q->kx != 0 || q->ky != 0 || p->want_table;
}

/* Static friction of a pushing point (physics/contact.py stick_friction): the bristle zin, projected on
 * the tangent plane and stretched by the slip over dt, pulls with m (k z + d s) inside the friction
 * circle mu N; beyond it the force is mu N along that and the bristle yields to match. */
static inline void stick_force(real m, real dt, contact_t *q) {
    const real *n = q->n, *s = q->slip;
    q->zn_dot = q->zin[0] * n[0] + q->zin[1] * n[1] + q->zin[2] * n[2];
    real z2[3], t2 = 0;
    for (int l = 0; l < 3; l++) {
        z2[l] = q->zin[l] - q->zn_dot * n[l] + dt * s[l];
        q->T[l] = m * (q->kk * z2[l] + q->dd * s[l]);
        t2 += q->T[l] * q->T[l];
    }
    q->size = sqrt(t2 + 1e-24);
    q->cap = q->mu * q->Nm;
    q->slide = q->size > q->cap;
    q->z2n = sqrt(z2[0] * z2[0] + z2[1] * z2[1] + z2[2] * z2[2] + 1e-30);
    const real el = q->cap / (m * q->kk);
    q->elastic = el <= q->z2n;
    q->kept = q->elastic ? el : q->z2n;
    for (int l = 0; l < 3; l++) {
        q->fv[l] = q->slide ? q->cap / q->size * q->T[l] : q->T[l];
        q->zn[l] = q->slide ? q->kept / q->size * q->T[l] : z2[l];
    }
}

/* Normal force, friction (regularized, or stick with the bristle zin over dt) and stiffness-gradient
 * force of a point below the surface (drive direction ex, track speed u). */
static inline __attribute__((always_inline)) void contact_force(const mf_args *p, const real *ex, real u, real m,
                                                                 const real *zin, real dt, contact_t *q,
                                                                 const int stick) {
    const real c = 0.5 / p->vs, eps2 = p->slip_eps * p->slip_eps;
    const real *n = q->n;
    q->Nm = q->push ? m * q->Nraw : 0;
    q->gk = -0.5 * m * q->dh * q->dh;
    q->en = ex[0] * n[0] + ex[1] * n[1] + ex[2] * n[2];
    real s2 = 0;
    for (int l = 0; l < 3; l++) {
        q->tv[l] = ex[l] - q->en * n[l];
        q->slip[l] = u * q->tv[l] - q->qd[l] + q->vn * n[l];
        s2 += q->slip[l] * q->slip[l];
    }
    if (stick) {
        q->smag = 1; q->th = q->G = q->ft = 0; /* the regularized law's intermediates, unused */
        q->zin[0] = zin[0]; q->zin[1] = zin[1]; q->zin[2] = zin[2];
        if (q->push) {
            stick_force(m, dt, q);
        } else {
            for (int l = 0; l < 3; l++) q->fv[l] = q->zn[l] = 0;
        }
    } else {
        q->smag = sqrt(s2 + eps2);
        q->th = tanh(q->smag * c);
        q->G = q->th / q->smag;
        q->ft = q->mu * q->Nm * q->G;
        for (int l = 0; l < 3; l++) q->fv[l] = q->ft * q->slip[l];
    }
    for (int l = 0; l < 3; l++) q->f[l] = q->Nm * n[l] + q->fv[l];
    q->f[0] += q->gk * q->kx;
    q->f[1] += q->gk * q->ky;
}

/* World drive direction e = R d_i of point i. */
static inline void drive_axis(const worker_t *wk, const real *R, int i, real *e) {
    const real d[3] = {wk->dx[i], wk->dy[i], wk->dz[i]};
    matvec(R, d, e);
}

/* Penetrable layer (physics/layer.py PenetrableLayer): every point between the support - floor and the
 * layer's top (where it is thicker than min_thickness) feels m (-d v + (0, 0, min(k (top - z), max_lift))),
 * bilinear in the cell locate_points found; added to F, tau (not to the terrain force Ft). */
static void layer_forces(const worker_t *wk, const state_t *s, real *F, real *tau) {
    const mf_args *p = wk->p;
    const int N = (int)p->N;
    const int64_t S = p->S;
    const real *m_pts = (const real *)p->m_pts;
    const real max_lift = p->layer_max_lift, floor_ = p->layer_floor, thin = p->layer_min_thickness;
    for (int i = 0; i < N; i++) {
        const real a = wk->fa[i], b = wk->fb[i];
        const real *c00 = wk->layer + wk->base[i], *c10 = c00 + 4 * S, *c01 = c00 + 4, *c11 = c00 + 4 * S + 4;
        const real w00 = (1 - a) * (1 - b), w10 = a * (1 - b), w01 = (1 - a) * b, w11 = a * b;
        real v[4];
        for (int c = 0; c < 4; c++) v[c] = w00 * c00[c] + w10 * c10[c] + w01 * c01[c] + w11 * c11[c];
        const real top = v[0], sup = v[1], z = s->xc[2] + wk->rz[i];
        if (!(z < top && z > sup - floor_ && top - sup > thin)) continue;
        const real r[3] = {wk->rx[i], wk->ry[i], wk->rz[i]};
        real qd[3], f[3], rf[3];
        cross(s->w, r, qd);
        real lift = v[2] * (top - z);
        lift = lift > max_lift ? max_lift : lift;
        for (int l = 0; l < 3; l++) f[l] = -m_pts[i] * v[3] * (qd[l] + s->vc[l]);
        f[2] += m_pts[i] * lift;
        cross(r, f, rf);
        for (int l = 0; l < 3; l++) {
            F[l] += f[l];
            tau[l] += rf[l];
        }
    }
}

/* Phase 1 over all points: lever arms, grid coordinates and the penetration of the bilinear
 * height; phase 2 over the points below the surface: full contact force, summed into F, tau. Compiled once
 * per combination of the options (point_forces dispatches), so the default path carries none of their branches. */
static inline __attribute__((always_inline)) void point_forces_with(worker_t *wk, const real *tab, const state_t *s,
                                                                    const real *zin, real dt, const real *u,
                                                                    forces_t *out, const int stick, const int cliff) {
    const mf_args *p = wk->p;
    const int N = (int)p->N, S = (int)p->S;
    const real *m_pts = (const real *)p->m_pts;
    const real inv_res = 1.0 / p->res, off = 0.5 * S - 0.5, top = (real)(S - 1);
    const real *R = s->R;
    locate_points(N, S, inv_res, off, top, s->R, s->xc, wk->px, wk->py, wk->pz, tab, wk->rx, wk->ry, wk->rz, wk->fa,
                  wk->fb, wk->dh, wk->base, wk->flags);
    if (cliff)
        cliff_penetration(p, N, S, tab, wk->cw, wk->fa, wk->fb, wk->base, wk->dh, wk->cA, wk->cB, wk->csA, wk->csB);
    int nc = 0;
    for (int i = 0; i < N; i++)
        if (wk->dh[i] > 0) wk->contact[nc++] = i;
    real F[3] = {0, 0, 0}, tau[3] = {0, 0, 0};
    int kept = 0;
    if (stick) memset(wk->zn, 0, sizeof(real) * 3 * N); /* points out of contact release their bristle */
    for (int t = 0; t < nc; t++) {
        contact_t q;
        if (!contact_normal(p, tab, s, wk, wk->contact[t], &q, cliff)) continue;
        wk->contact[kept++] = q.i; /* the reverse pass visits only the points with a force */
        real ex[3];
        drive_axis(wk, R, q.i, ex);
        contact_force(p, ex, u[q.i], m_pts[q.i], stick ? zin + 3 * q.i : NULL, dt, &q, stick);
        if (stick) memcpy(wk->zn + 3 * q.i, q.zn, sizeof(q.zn));
        real rf[3];
        cross(q.r, q.f, rf);
        for (int l = 0; l < 3; l++) {
            F[l] += q.f[l];
            tau[l] += rf[l];
        }
    }
    memcpy(out->F, F, sizeof(F));  /* the terrain force alone (Ft) */
    if (wk->layer) layer_forces(wk, s, F, tau);
    memcpy(out->Ftot, F, sizeof(F));
    memcpy(out->tau, tau, sizeof(tau));
    out->ncontact = kept;
}

static void point_forces(worker_t *wk, const real *tab, const state_t *s, const real *zin, real dt, const real *u,
                         forces_t *out) {
    const mf_args *p = wk->p;
    if (p->stick) {
        if (p->cliff) point_forces_with(wk, tab, s, zin, dt, u, out, 1, 1);
        else point_forces_with(wk, tab, s, zin, dt, u, out, 1, 0);
    } else {
        if (p->cliff) point_forces_with(wk, tab, s, zin, dt, u, out, 0, 1);
        else point_forces_with(wk, tab, s, zin, dt, u, out, 0, 0);
    }
}

/* Rigid-body intermediates of one step, kept for its reverse pass. */
typedef struct {
    real F[3], tau[3], wb[3], Jw[3], y[3], wdb[3], wdot[3];
    expmap_t e;
    real E[9];
} body_t;

static void body_step(const mf_args *p, const state_t *s, const forces_t *fo, real dt, state_t *o, body_t *bt) {
    const real *J = (const real *)p->J, *Ji = (const real *)p->Jinv;
    const real M = p->mass;
    memcpy(bt->F, fo->Ftot, sizeof(bt->F));
    bt->F[2] -= M * p->gravity;
    memcpy(bt->tau, fo->tau, sizeof(bt->tau));
    real taub[3], c[3];
    matTvec(s->R, s->w, bt->wb);
    matTvec(s->R, bt->tau, taub);
    matvec(J, bt->wb, bt->Jw);
    cross(bt->wb, bt->Jw, c);
    for (int l = 0; l < 3; l++) bt->y[l] = taub[l] - c[l];
    matvec(Ji, bt->y, bt->wdb);
    matvec(s->R, bt->wdb, bt->wdot);
    real phi[3];
    for (int l = 0; l < 3; l++) {
        o->vc[l] = s->vc[l] + dt * bt->F[l] / M;
        o->w[l] = s->w[l] + dt * bt->wdot[l];
        o->xc[l] = s->xc[l] + dt * o->vc[l];
        phi[l] = o->w[l] * dt;
    }
    expmap(phi, &bt->e, bt->E);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            o->R[3 * i + j] = bt->E[3 * i] * s->R[j] + bt->E[3 * i + 1] * s->R[3 + j] + bt->E[3 * i + 2] * s->R[6 + j];
}

static inline int points_vary(const mf_args *p) { return p->pb_rs != 0 || p->pb_ts != 0; }

/* The body points of rollout r at step k into the worker's structure-of-arrays copy. */
static void load_points(worker_t *wk, int64_t r, int64_t k) {
    const mf_args *p = wk->p;
    const int64_t off = (r * p->pb_rs + k * p->pb_ts) * p->N * 3;
    const real *pb = (const real *)p->pb + off, *db = (const real *)p->db + off;
    for (int64_t i = 0; i < p->N; i++) {
        wk->px[i] = pb[3 * i]; wk->py[i] = pb[3 * i + 1]; wk->pz[i] = pb[3 * i + 2];
        wk->dx[i] = db[3 * i]; wk->dy[i] = db[3 * i + 1]; wk->dz[i] = db[3 * i + 2];
    }
}

static inline const real *world_table(const mf_args *p, const real *table, int64_t r) {
    int64_t w = p->Bw == 1 ? 0 : r / p->K;
    return table + w * p->S * p->S * 4;
}

/* interpolation='cliff': rollout r's ramp widths in a table (or its gradient) laid out as p->table */
static inline const real *world_widths(const mf_args *p, const real *table, int64_t r) {
    int64_t w = p->Bw == 1 ? 0 : r / p->K;
    return table + p->Bw * p->S * p->S * 4 + w * p->S * p->S * 2;
}

static void load_state(const mf_args *p, int64_t r, state_t *s) {
    memcpy(s->xc, (const real *)p->xc0 + 3 * r, 3 * sizeof(real));
    memcpy(s->vc, (const real *)p->vc0 + 3 * r, 3 * sizeof(real));
    memcpy(s->R, (const real *)p->R0 + 9 * r, 9 * sizeof(real));
    memcpy(s->w, (const real *)p->w0 + 3 * r, 3 * sizeof(real));
}

static void saved_state(const mf_args *p, int64_t r, int64_t k, state_t *s) { /* state after step k */
    int64_t T = p->T;
    memcpy(s->xc, (const real *)p->X + 3 * (r * T + k), 3 * sizeof(real));
    memcpy(s->vc, (const real *)p->V + 3 * (r * T + k), 3 * sizeof(real));
    memcpy(s->R, (const real *)p->Rt + 9 * (r * T + k), 9 * sizeof(real));
    memcpy(s->w, (const real *)p->W + 3 * (r * T + k), 3 * sizeof(real));
}

static void track_speeds(const mf_args *p, int64_t r, int64_t k, real *u) {
    const real *ctrl = (const real *)p->ctrl + (r * p->T + k) * p->C, *A = (const real *)p->A;
    for (int64_t i = 0; i < p->N; i++) u[i] = 0;
    for (int64_t c = 0; c < p->C; c++) {
        real v = ctrl[c];
        if (v == 0) continue;
        for (int64_t i = 0; i < p->N; i++) u[i] += v * A[c * p->N + i];
    }
}

/* ------------------------------------------------------------------ forward */
static void *forward_worker(void *arg) {
    worker_t *wk = (worker_t *)arg;
    const mf_args *p = wk->p;
    const int64_t T = p->T;
    const real dt = p->dt / p->substeps;
    real *u = wk->u;
    for (int64_t r = wk->r0; r < wk->r1; r++) {
        const real *tab = world_table(p, (const real *)p->table, r);
        if (p->cliff) wk->cw = world_widths(p, (const real *)p->table, r);
        wk->layer = p->layer ? (const real *)p->layer + (p->layer_Bw == 1 ? 0 : r / p->K) * p->S * p->S * 4 : NULL;
        state_t s, o;
        load_state(p, r, &s);
        if (p->stick) {
            if (p->Z0) memcpy(wk->z, (const real *)p->Z0 + 3 * p->N * r, sizeof(real) * 3 * p->N);
            else memset(wk->z, 0, sizeof(real) * 3 * p->N); /* bristles start relaxed */
        }
        for (int64_t k = 0; k < T; k++) {
            track_speeds(p, r, k, u);
            if (points_vary(p)) load_points(wk, r, k);
            if (p->stick && p->Z) memcpy((real *)p->Z + 3 * p->N * (r * T + k), wk->z, sizeof(real) * 3 * p->N);
            forces_t fo;
            for (int64_t j = 0; j < p->substeps; j++) {
                body_t bt;
                point_forces(wk, tab, &s, wk->z, dt, u, &fo);
                body_step(p, &s, &fo, dt, &o, &bt);
                s = o;
                if (p->stick) { real *t = wk->z; wk->z = wk->zn; wk->zn = t; }
            }
            if (p->Ft) memcpy((real *)p->Ft + 3 * (r * T + k), fo.F, 3 * sizeof(real));
            memcpy((real *)p->X + 3 * (r * T + k), s.xc, 3 * sizeof(real));
            memcpy((real *)p->V + 3 * (r * T + k), s.vc, 3 * sizeof(real));
            memcpy((real *)p->Rt + 9 * (r * T + k), s.R, 9 * sizeof(real));
            memcpy((real *)p->W + 3 * (r * T + k), s.w, 3 * sizeof(real));
        }
        if (p->stick && p->ZT) memcpy((real *)p->ZT + 3 * p->N * r, wk->z, sizeof(real) * 3 * p->N);
    }
    return NULL;
}

/* ------------------------------------------------------------------ reverse */
/* Reverse pass of one (sub-)step at the start state s: the cotangent g of its output state is
 * replaced by the cotangent of s; gu [N] receives the track-speed cotangents; the map, point and
 * parameter gradients are accumulated into the worker's buffers. */
/* Reverse pass of the stick friction of a pushing point: gf is the cotangent of its friction force,
 * gzn that of its new bristle; adds to the slip, normal, load, mu, k, d and mass cotangents and writes the
 * cotangent of its old bristle into gzin. */
static void stick_vjp(const contact_t *q, real m, real dt, const real *gf, const real *gzn, real *gslip, real *gn,
                      real *gNm, real *gmu, real *gkk, real *gdd, real *gm, real *gzin) {
    const real *n = q->n, *s = q->slip, kk = q->kk, dd = q->dd;
    real z2[3], gT[3], gz2[3], gcap = 0, gs[3] = {0, 0, 0};
    for (int l = 0; l < 3; l++) z2[l] = q->zin[l] - q->zn_dot * n[l] + dt * s[l];
    if (q->slide) {
        /* fv = cap T / |T|; zn = kept T / |T| with kept = cap / (m k) (elastic) or |z2| */
        real Th[3], d4 = 0, gc = 0;
        for (int l = 0; l < 3; l++) {
            Th[l] = q->T[l] / q->size;
            d4 += Th[l] * gf[l];
            gc += gzn[l] * q->T[l];
        }
        gcap = d4;
        const real gkept = gc / q->size, gsize = -gc * q->kept / (q->size * q->size);
        for (int l = 0; l < 3; l++) {
            gT[l] = q->cap / q->size * (gf[l] - d4 * Th[l]) + q->kept / q->size * gzn[l] + gsize * Th[l];
            gz2[l] = q->elastic ? 0 : gkept * z2[l] / q->z2n;
        }
        if (q->elastic) {
            gcap += gkept / (m * kk);
            *gm += -gkept * q->cap / (m * m * kk);
            *gkk += -gkept * q->cap / (m * kk * kk);
        }
    } else {
        for (int l = 0; l < 3; l++) { gT[l] = gf[l]; gz2[l] = gzn[l]; }
    }
    /* T = m (k z2 + d s) */
    real zT = 0, sT = 0, uT = 0;
    for (int l = 0; l < 3; l++) {
        gz2[l] += m * kk * gT[l];
        gs[l] += m * dd * gT[l];
        zT += z2[l] * gT[l];
        sT += s[l] * gT[l];
        uT += (kk * z2[l] + dd * s[l]) * gT[l];
    }
    *gkk += m * zT;
    *gdd += m * sT;
    *gm += uT;
    /* z2 = zin - (zin.n) n + dt s */
    real ng = gz2[0] * n[0] + gz2[1] * n[1] + gz2[2] * n[2];
    for (int l = 0; l < 3; l++) {
        gs[l] += dt * gz2[l];
        gzin[l] = gz2[l] - ng * n[l];
        gn[l] += -q->zn_dot * gz2[l] - ng * q->zin[l];
        gslip[l] += gs[l];
    }
    /* cap = mu Nm */
    *gmu += q->Nm * gcap;
    *gNm += q->mu * gcap;
}

static inline __attribute__((always_inline)) void step_vjp_with(worker_t *wk, const real *tab, real *gtab,
                                                                const state_t *s, const real *zin, const real *u,
                                                                real dt, const real *gFt, real *g_pb, real *g_db,
                                                                state_t *g, real *gu, const int stick, const int cliff) {
    const mf_args *p = wk->p;
    const int64_t S = p->S;
    const real M = p->mass;
    const real *J = (const real *)p->J, *Ji = (const real *)p->Jinv;
    const real *m_pts = (const real *)p->m_pts;
    forces_t fo;
    body_t bt;
    state_t o;
    point_forces_with(wk, tab, s, zin, dt, u, &fo, stick, cliff);
    body_step(p, s, &fo, dt, &o, &bt);
    const real *R = s->R;
    if (stick) memset(wk->gz2, 0, sizeof(real) * 3 * p->N); /* bristles out of contact: no cotangent */
    state_t gi; /* cotangent of the start state */
    real gvp[3], gwp[3], gE[9], gphi[3];
    /* x' = x + dt v' */
    for (int l = 0; l < 3; l++) {
        gi.xc[l] = g->xc[l];
        gvp[l] = g->vc[l] + dt * g->xc[l];
    }
    /* R' = E R */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            gi.R[3 * i + j] = bt.E[i] * g->R[j] + bt.E[3 + i] * g->R[3 + j] + bt.E[6 + i] * g->R[6 + j];
            gE[3 * i + j] = g->R[3 * i] * R[3 * j] + g->R[3 * i + 1] * R[3 * j + 1] + g->R[3 * i + 2] * R[3 * j + 2];
        }
    expmap_vjp(&bt.e, gE, gphi);
    real gwdot[3], gF[3], FgV = 0;
    for (int l = 0; l < 3; l++) {
        gwp[l] = g->w[l] + dt * gphi[l];
        gi.w[l] = gwp[l];           /* w' = w + dt wdot */
        gwdot[l] = dt * gwp[l];
        gi.vc[l] = gvp[l];          /* v' = v + dt F / M */
        gF[l] = dt / M * gvp[l];
        FgV += bt.F[l] * gvp[l];
    }
    wk->g_mass += -dt / (M * M) * FgV - p->gravity * gF[2];
    /* wdot = R wdb */
    real gwdb[3], gy[3], gwb[3], gJw[3], gtau[3], tmp[3];
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) gi.R[3 * a + b] += gwdot[a] * bt.wdb[b];
    matTvec(R, gwdot, gwdb);
    /* wdb = Jinv y */
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) wk->g_Jinv[3 * a + b] += gwdb[a] * bt.y[b];
    matTvec(Ji, gwdb, gy);
    /* y = R^T tau - wb x Jw */
    cross(bt.Jw, gy, gwb);
    cross(gy, bt.wb, gJw);
    for (int l = 0; l < 3; l++) { gwb[l] = -gwb[l]; gJw[l] = -gJw[l]; }
    matTvec(J, gJw, tmp);
    for (int l = 0; l < 3; l++) gwb[l] += tmp[l];
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) wk->g_J[3 * a + b] += gJw[a] * bt.wb[b];
    matvec(R, gy, gtau);
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) gi.R[3 * a + b] += bt.tau[a] * gy[b] + s->w[a] * gwb[b];
    matvec(R, gwb, tmp);
    for (int l = 0; l < 3; l++) gi.w[l] += tmp[l];

    /* per contact point: f = N n + ft slip; F += f; tau += r x f */
    const real c = 0.5 / p->vs;
    for (int t = 0; t < fo.ncontact; t++) {
        contact_t q;
        real ex[3], gex[3] = {0, 0, 0};
        contact_normal(p, tab, s, wk, wk->contact[t], &q, cliff);
        drive_axis(wk, R, q.i, ex);
        contact_force(p, ex, u[q.i], m_pts[q.i], stick ? zin + 3 * q.i : NULL, dt, &q, stick);
        /* the forward's intermediates, by the names of the formulas */
        const int i = q.i;
        const real a = q.a, b = q.b, A = q.A, B = q.B, sA = q.sA, sB = q.sB, sx = q.sx, sy = q.sy, dh = q.dh;
        const real w00 = q.w00, w10 = q.w10, w01 = q.w01;
        const real w11 = q.w11, kk = q.kk, dd = q.dd, mu = q.mu, hx = q.hx, hy = q.hy, nz = q.nz, L = q.L;
        const real kx = q.kx, ky = q.ky, gk = q.gk;
        const real vn = q.vn, Nraw = q.Nraw, Nm = q.Nm, en = q.en, smag = q.smag, th = q.th, G = q.G, ft = q.ft;
        const real mi = m_pts[i];
        const real *n = q.n, *r = q.r, *qd = q.qd, *tv = q.tv, *slip = q.slip, *f = q.f;
        const real *v00 = q.v00, *v10 = q.v10, *v01 = q.v01, *v11 = q.v11;
        const int64_t n00 = q.n00;
        /* cotangent of f: from F and from tau = sum r x f */
        real gf[3], gr[3];
        cross(gtau, r, gf);
        for (int l = 0; l < 3; l++) gf[l] += gF[l] + (gFt ? gFt[l] : 0);
        cross(f, gtau, gr);
        /* f += gk (kx, ky, 0), gk = -1/2 m dh^2 */
        real ggk = gf[0] * kx + gf[1] * ky;
        real gkx = gk * gf[0], gky = gk * gf[1];
        wk->g_m_pts[i] += ggk * (-0.5 * dh * dh);
        real gdh = ggk * (-mi * dh);
        /* f = Nm n + fv */
        real gNm = gf[0] * n[0] + gf[1] * n[1] + gf[2] * n[2];
        real gn[3], gslip[3], gqd[3], gmu = 0, gkk_f = 0, gdd_f = 0;
        for (int l = 0; l < 3; l++) { gn[l] = Nm * gf[l]; gslip[l] = 0; }
        if (stick) {
            if (q.push)
                stick_vjp(&q, mi, dt, gf, wk->gz + 3 * i, gslip, gn, &gNm, &gmu, &gkk_f, &gdd_f, &wk->g_m_pts[i],
                          wk->gz2 + 3 * i);
        } else {
            /* fv = ft slip, ft = mu Nm G, G = tanh(c smag) / smag */
            real gft = gf[0] * slip[0] + gf[1] * slip[1] + gf[2] * slip[2];
            for (int l = 0; l < 3; l++) gslip[l] = ft * gf[l];
            gmu = gft * Nm * G;
            gNm += gft * mu * G;
            real gG = gft * mu * Nm;
            real gsmag = gG * (c * (1 - th * th) - G) / smag;
            for (int l = 0; l < 3; l++) gslip[l] += gsmag * slip[l] / smag;
        }
        /* slip = u tv - qd + vn n */
        gu[i] += gslip[0] * tv[0] + gslip[1] * tv[1] + gslip[2] * tv[2];
        real gvn = gslip[0] * n[0] + gslip[1] * n[1] + gslip[2] * n[2];
        real gtv[3];
        for (int l = 0; l < 3; l++) {
            gtv[l] = u[i] * gslip[l];
            gqd[l] = -gslip[l];
            gn[l] += vn * gslip[l];
        }
        /* tv = ex - (ex.n) n */
        real gtn = gtv[0] * n[0] + gtv[1] * n[1] + gtv[2] * n[2];
        for (int l = 0; l < 3; l++) {
            gex[l] += gtv[l] - gtn * n[l];
            gn[l] += -en * gtv[l] - gtn * ex[l];
        }
        /* Nm = m L (kk dh - dd vn) where it pushes, else 0 */
        real gNraw = 0;
        if (q.push) {
            wk->g_m_pts[i] += gNm * Nraw;
            gNraw = mi * gNm;
        }
        real gkk = gNraw * dh * L + gkk_f, gL = gNraw * (kk * dh - dd * vn), gdd = -gNraw * L * vn + gdd_f;
        gdh += gNraw * kk * L;
        gvn += -gNraw * L * dd;
        /* vn = qd . n */
        for (int l = 0; l < 3; l++) {
            gqd[l] += gvn * n[l];
            gn[l] += gvn * qd[l];
        }
        /* n = (-hx, -hy, 1) nz; L = 1 / nz; nz = (1 + hx^2 + hy^2)^(-1/2) */
        real gnz = -gL * L * L - gn[0] * hx - gn[1] * hy + gn[2];
        real nz3 = nz * nz * nz;
        real ghx = -gn[0] * nz - gnz * hx * nz3;
        real ghy = -gn[1] * nz - gnz * hy * nz3;
        /* dh = h - q_z */
        real gh = gdh;
        real gq[3] = {0, 0, -gdh};
        /* slopes: the height's at the cliff coordinates (A, B) = (a, b) without the cliff option, where
         * dA/da = sA and dB/db = sB; the stiffness's at (a, b) */
        real gHx = ghx * sx * sA, gHy = ghy * sy * sB, gKx = gkx * sx, gKy = gky * sy;
        real gA = gHy * ((v11[0] - v10[0]) - (v01[0] - v00[0]));
        real gB = gHx * ((v11[0] - v01[0]) - (v10[0] - v00[0]));
        real ga = gKy * ((v11[1] - v10[1]) - (v01[1] - v00[1]));
        real gb = gKx * ((v11[1] - v01[1]) - (v10[1] - v00[1]));
        /* interpolated properties: the height at (A, B), the others at (a, b) */
        const real gp[4] = {gh, gkk, gdd, gmu};
        gA += gh * ((1 - B) * (v10[0] - v00[0]) + B * (v11[0] - v01[0]));
        gB += gh * ((1 - A) * (v01[0] - v00[0]) + A * (v11[0] - v10[0]));
        /* the cliff coordinates: A = T(u(a, w), e(w)), sA = T_u / w (hx = Hx sx sA); the ramp widths w are
         * an input (their dependence on the heights is differentiated outside the kernel) */
        real gwx = 0, gwy = 0;
        remap_t ra, rb; /* recomputed: the forward keeps only A, B and their slopes */
        ra.w = rb.w = 1;
        if (cliff) cliff_coords(p, wk->cw + n00 / 2, a, b, &ra, &rb);
        if (ra.w < 1) gwx = remap_vjp(&ra, gA, ghx * sx * ((v10[0] - v00[0]) * (1 - B) + (v11[0] - v01[0]) * B), &ga);
        if (rb.w < 1) gwy = remap_vjp(&rb, gB, ghy * sy * ((v01[0] - v00[0]) * (1 - A) + (v11[0] - v10[0]) * A), &gb);
        ga += gA * sA;
        gb += gB * sB;
        for (int ch = 1; ch < 4; ch++) {
            ga += gp[ch] * ((1 - b) * (v10[ch] - v00[ch]) + b * (v11[ch] - v01[ch]));
            gb += gp[ch] * ((1 - a) * (v01[ch] - v00[ch]) + a * (v11[ch] - v10[ch]));
        }
        if (gtab) {
            real *g00 = gtab + n00, *g10 = g00 + 4 * S, *g01 = g00 + 4, *g11 = g00 + 4 * S + 4;
            for (int ch = 1; ch < 4; ch++) {
                g00[ch] += gp[ch] * w00;
                g10[ch] += gp[ch] * w10;
                g01[ch] += gp[ch] * w01;
                g11[ch] += gp[ch] * w11;
            }
            g00[0] += gh * (1 - A) * (1 - B) - gHx * (1 - B) - gHy * (1 - A);
            g10[0] += gh * A * (1 - B) + gHx * (1 - B) - gHy * A;
            g01[0] += gh * (1 - A) * B - gHx * B + gHy * (1 - A);
            g11[0] += gh * A * B + gHx * B + gHy * A;
            if (cliff) {
                wk->gcw[n00 / 2] += gwx;
                wk->gcw[n00 / 2 + 1] += gwy;
            }
            g00[1] += -gKx * (1 - b) - gKy * (1 - a);
            g10[1] += gKx * (1 - b) - gKy * a;
            g01[1] += -gKx * b + gKy * (1 - a);
            g11[1] += gKx * b + gKy * a;
        }
        gq[0] += ga * sx;
        gq[1] += gb * sy;
        /* q = xc + r, qd = vc + w x r, r = R pb */
        real t1[3], t2[3];
        cross(r, gqd, t1);
        cross(gqd, s->w, t2);
        for (int l = 0; l < 3; l++) {
            gi.xc[l] += gq[l];
            gi.vc[l] += gqd[l];
            gi.w[l] += t1[l];
            gr[l] += gq[l] + t2[l];
        }
        const real pbi[3] = {wk->px[i], wk->py[i], wk->pz[i]}, dbi[3] = {wk->dx[i], wk->dy[i], wk->dz[i]};
        real *gpbi = g_pb + 3 * i, *gdbi = g_db + 3 * i;
        for (int a2 = 0; a2 < 3; a2++)
            for (int b2 = 0; b2 < 3; b2++) {
                gi.R[3 * a2 + b2] += gr[a2] * pbi[b2] + gex[a2] * dbi[b2]; /* r = R pb, e = R d */
                gpbi[b2] += R[3 * a2 + b2] * gr[a2];
                gdbi[b2] += R[3 * a2 + b2] * gex[a2];
            }
    }
    *g = gi;
}

/* step_vjp compiled once per combination of the options, as point_forces. */
static void step_vjp(worker_t *wk, const real *tab, real *gtab, const state_t *s, const real *zin, const real *u,
                     real dt, const real *gFt, real *g_pb, real *g_db, state_t *g, real *gu) {
    const mf_args *p = wk->p;
    if (p->stick) {
        if (p->cliff) step_vjp_with(wk, tab, gtab, s, zin, u, dt, gFt, g_pb, g_db, g, gu, 1, 1);
        else step_vjp_with(wk, tab, gtab, s, zin, u, dt, gFt, g_pb, g_db, g, gu, 1, 0);
    } else {
        if (p->cliff) step_vjp_with(wk, tab, gtab, s, zin, u, dt, gFt, g_pb, g_db, g, gu, 0, 1);
        else step_vjp_with(wk, tab, gtab, s, zin, u, dt, gFt, g_pb, g_db, g, gu, 0, 0);
    }
}

static void *backward_worker(void *arg) {
    worker_t *wk = (worker_t *)arg;
    const mf_args *p = wk->p;
    const int64_t T = p->T, N = p->N, C = p->C, nsub = p->substeps;
    const real dt = p->dt / nsub;
    const real *A = (const real *)p->A;
    real *u = wk->u, *gu = wk->gu;
    for (int64_t r = wk->r0; r < wk->r1; r++) {
        const real *tab = world_table(p, (const real *)p->table, r);
        real *gtab = wk->g_table ? (real *)world_table(p, wk->g_table, r) : NULL;
        if (p->cliff) {
            wk->cw = world_widths(p, (const real *)p->table, r);
            wk->gcw = wk->g_table ? (real *)world_widths(p, wk->g_table, r) : NULL;
        }
        state_t g, s;
        memset(&g, 0, sizeof(g));
        if (p->stick) memset(wk->gz, 0, sizeof(real) * 3 * N); /* the final bristles feed no loss */
        for (int64_t k = T - 1; k >= 0; k--) {
            /* cotangent of the state after step k: from step k + 1 and from the loss */
            const real *ox = (const real *)p->gX + 3 * (r * T + k), *ov = (const real *)p->gV + 3 * (r * T + k);
            const real *oR = (const real *)p->gR + 9 * (r * T + k), *ow = (const real *)p->gW + 3 * (r * T + k);
            for (int l = 0; l < 3; l++) { g.xc[l] += ox[l]; g.vc[l] += ov[l]; g.w[l] += ow[l]; }
            for (int l = 0; l < 9; l++) g.R[l] += oR[l];
            if (k == 0) load_state(p, r, &s);
            else saved_state(p, r, k - 1, &s);
            track_speeds(p, r, k, u);
            if (points_vary(p)) load_points(wk, r, k);
            const int64_t pofs = (r * p->pb_rs + k * p->pb_ts) * N * 3;
            real *g_pb = points_vary(p) ? (real *)p->g_pb + pofs : wk->g_pb;
            real *g_db = points_vary(p) ? (real *)p->g_db + pofs : wk->g_db;
            memset(gu, 0, sizeof(real) * N);
            /* sub-step start states (and bristles), recomputed from the step's start */
            wk->sub[0] = s;
            if (p->stick) memcpy(wk->zsub, (const real *)p->Z + 3 * N * (r * T + k), sizeof(real) * 3 * N);
            for (int64_t j = 1; j < nsub; j++) {
                forces_t fo;
                body_t bt;
                point_forces(wk, tab, &wk->sub[j - 1], wk->zsub + 3 * N * (j - 1), dt, u, &fo);
                body_step(p, &wk->sub[j - 1], &fo, dt, &wk->sub[j], &bt);
                if (p->stick) memcpy(wk->zsub + 3 * N * j, wk->zn, sizeof(real) * 3 * N);
            }
            const real *gFt = p->gFt ? (const real *)p->gFt + 3 * (r * T + k) : NULL;
            for (int64_t j = nsub - 1; j >= 0; j--) {
                step_vjp(wk, tab, gtab, &wk->sub[j], p->stick ? wk->zsub + 3 * N * j : NULL, u, dt,
                         j == nsub - 1 ? gFt : NULL, g_pb, g_db, &g, gu);
                if (p->stick) { real *t = wk->gz; wk->gz = wk->gz2; wk->gz2 = t; }
            }
            if (p->want_ctrl) {
                real *gc = (real *)p->g_ctrl + (r * T + k) * C;
                for (int64_t cc = 0; cc < C; cc++) {
                    real acc = 0;
                    for (int64_t i = 0; i < N; i++) acc += gu[i] * A[cc * N + i];
                    gc[cc] = acc;
                }
            }
        }
        memcpy((real *)p->g_xc0 + 3 * r, g.xc, 3 * sizeof(real));
        memcpy((real *)p->g_vc0 + 3 * r, g.vc, 3 * sizeof(real));
        memcpy((real *)p->g_R0 + 9 * r, g.R, 9 * sizeof(real));
        memcpy((real *)p->g_w0 + 3 * r, g.w, 3 * sizeof(real));
    }
    return NULL;
}

/* ------------------------------------------------------------------ entry points */
static int init_worker(worker_t *wk, const mf_args *p, int64_t r0, int64_t r1, int reverse) {
    memset(wk, 0, sizeof(*wk));
    wk->p = p;
    wk->r0 = r0;
    wk->r1 = r1;
    int64_t N = p->N;
    wk->rx = (real *)malloc(sizeof(real) * N * 18);
    wk->base = (int *)malloc(sizeof(int) * N * 3);
    wk->sub = (state_t *)malloc(sizeof(state_t) * (p->substeps > 0 ? p->substeps : 1));
    if (reverse) {
        wk->g_pb = (real *)calloc(N * 7, sizeof(real));
        if (!wk->g_pb) return -1;
        wk->g_m_pts = wk->g_pb + 3 * N;
        wk->g_db = wk->g_pb + 4 * N;
    }
    if (!wk->rx || !wk->base || !wk->sub) return -1;
    wk->ry = wk->rx + N; wk->rz = wk->rx + 2 * N; wk->fa = wk->rx + 3 * N; wk->fb = wk->rx + 4 * N;
    wk->dh = wk->rx + 5 * N; wk->px = wk->rx + 6 * N; wk->py = wk->rx + 7 * N; wk->pz = wk->rx + 8 * N;
    wk->u = wk->rx + 9 * N; wk->gu = wk->rx + 10 * N;
    wk->dx = wk->rx + 11 * N; wk->dy = wk->rx + 12 * N; wk->dz = wk->rx + 13 * N;
    wk->cA = wk->rx + 14 * N; wk->cB = wk->rx + 15 * N; wk->csA = wk->rx + 16 * N; wk->csB = wk->rx + 17 * N;
    wk->flags = wk->base + N; wk->contact = wk->base + 2 * N;
    if (p->stick) { /* bristles: z, zn; reverse also gz, gz2 and the sub-step starts */
        int64_t nsub = p->substeps > 0 ? p->substeps : 1;
        wk->z = (real *)calloc(3 * N * (reverse ? 4 + nsub : 2), sizeof(real));
        if (!wk->z) return -1;
        wk->zn = wk->z + 3 * N;
        if (reverse) { wk->gz = wk->z + 6 * N; wk->gz2 = wk->z + 9 * N; wk->zsub = wk->z + 12 * N; }
    }
    load_points(wk, 0, 0);
    return 0;
}

static void free_worker(worker_t *wk) {
    free(wk->rx);
    free(wk->base);
    free(wk->sub);
    free(wk->g_pb);
    /* z, zn, gz, gz2 are swapped while running: free the block through whichever points at its start */
    real *zs[4] = {wk->z, wk->zn, wk->gz, wk->gz2}, *lo = NULL;
    for (int t = 0; t < 4; t++)
        if (zs[t] && (!lo || zs[t] < lo)) lo = zs[t];
    free(lo);
}

static int run(const mf_args *p, int reverse) {
    if (p->R <= 0 || p->T <= 0) return 0; /* nothing to simulate (outputs are empty) */
    int64_t nt = p->nthreads < 1 ? 1 : p->nthreads;
    if (nt > p->R) nt = p->R;
    if (p->N >= (1 << 29) || 4 * p->S * p->S >= ((int64_t)1 << 31)) return -2; /* int indices */
    /* partition: whole worlds per thread when there are enough worlds (no shared map rows in the
     * reverse pass), else rollouts, each thread then accumulating the map gradient privately */
    int by_world = reverse && p->Bw > 1 && p->Bw >= nt;
    int private_table = reverse && p->want_table && !by_world && nt > 1;
    int64_t table_len = p->Bw * p->S * p->S * (p->cliff ? 6 : 4);
    worker_t *wk = (worker_t *)calloc(nt, sizeof(worker_t));
    pthread_t *th = (pthread_t *)calloc(nt, sizeof(pthread_t));
    if (!wk || !th) { free(wk); free(th); return -1; }
    int err = 0;
    for (int64_t t = 0; t < nt; t++) {
        int64_t r0, r1;
        if (by_world) {
            r0 = (p->Bw * t / nt) * p->K;
            r1 = (p->Bw * (t + 1) / nt) * p->K;
        } else {
            r0 = p->R * t / nt;
            r1 = p->R * (t + 1) / nt;
        }
        if (init_worker(&wk[t], p, r0, r1, reverse)) err = -1;
        if (reverse && p->want_table) {
            if (private_table && t > 0) {
                wk[t].g_table = (real *)calloc(table_len, sizeof(real));
                if (!wk[t].g_table) err = -1;
            } else {
                wk[t].g_table = (real *)p->g_table;
            }
        }
    }
    if (!err) {
        void *(*fn)(void *) = reverse ? backward_worker : forward_worker;
        int64_t started = 0;
        for (int64_t t = 1; t < nt; t++) {
            if (pthread_create(&th[t], NULL, fn, &wk[t])) break;
            started = t;
        }
        /* threads that could not be started run here, serially */
        for (int64_t t = started + 1; t < nt; t++) fn(&wk[t]);
        fn(&wk[0]);
        for (int64_t t = 1; t <= started; t++) pthread_join(th[t], NULL);
        if (reverse) {
            real *g_table = (real *)p->g_table;
            for (int64_t t = 0; t < nt; t++) {
                if (private_table && t > 0) {
                    for (int64_t i = 0; i < table_len; i++) g_table[i] += wk[t].g_table[i];
                }
                if (p->want_params) {
                    real *gpb = (real *)p->g_pb, *gdb = (real *)p->g_db, *gm = (real *)p->g_m_pts;
                    if (!points_vary(p))
                        for (int64_t i = 0; i < 3 * p->N; i++) {
                            gpb[i] += wk[t].g_pb[i];
                            gdb[i] += wk[t].g_db[i];
                        }
                    for (int64_t i = 0; i < p->N; i++) gm[i] += wk[t].g_m_pts[i];
                    ((real *)p->g_mass)[0] += wk[t].g_mass;
                    for (int i = 0; i < 9; i++) {
                        ((real *)p->g_J)[i] += wk[t].g_J[i];
                        ((real *)p->g_Jinv)[i] += wk[t].g_Jinv[i];
                    }
                }
            }
        }
    }
    for (int64_t t = 0; t < nt; t++) {
        if (private_table && t > 0) free(wk[t].g_table);
        free_worker(&wk[t]);
    }
    free(wk);
    free(th);
    return err;
}

int NAME(mf_forward)(const mf_args *p) { return run(p, 0); }
int NAME(mf_backward)(const mf_args *p) { return run(p, 1); }
int NAME(mf_args_size)(void) { return (int)sizeof(mf_args); }
