/* The bare D2Q9 lattice of benchmarks/probe_lattice_reverse.py, forward and checkpointed
 * gradient, compiled: what a checkpointed adjoint costs against its own forward on this
 * CPU when neither XLA's fusion nor its buffer handling is in the way.
 *
 * Same model as the probe: zero-centred populations g = f - w, BGK with relaxation time tau,
 * periodic pull streaming fused into the collision (one pass reads 9 neighbours, writes 9),
 * the grid (NX, NY) row-major with y fastest, as the (Q, NX, NY) JAX array. Loss
 * L = sum g_T^2; its gradient with respect to tau and the initial populations.
 *
 * The adjoint of one step g' = C(S g) at a node x, where the streamed populations are
 * h_i = g_i(x - c_i): with A = sum w_k l_k, V = sum w_k l_k c_k, T = sum w_k l_k c_k c_k
 * (l = dL/dg' at x), u = j / rho and
 *     Q(u) = 3 V.u + 4.5 u.T.u - 1.5 u^2 A,  grad Q = 3 V + 9 T u - 3 A u,
 * dL/dh_i = (1 - omega) l_i + omega (A + Q + grad Q . (c_i - u)), scattered back along the
 * streaming, dL/dg_i(x - c_i) = dL/dh_i(x); dL/dtau = sum l_i (h_i - h_eq,i) / tau^2, where
 * sum l_i h_eq,i = A drho + rho Q(u) comes from the same node sums (re-deriving h_eq per
 * direction made the adjoint twice as slow). Each destination is written by exactly one
 * node, so the pass is parallel as the forward.
 *
 * Built by benchmarks/probe_native_adjoint.py (gcc -O3 -march=native -fopenmp), called
 * through ctypes on numpy buffers. Not part of granjax: a measurement of what the hardware
 * allows, for docs/inverse.md.
 */
#include <stddef.h>
#include <string.h>

#define Q 9
static const int CX[Q] = {0, 1, 0, -1, 0, 1, -1, -1, 1};
static const int CY[Q] = {0, 0, 1, 0, -1, 1, 1, -1, -1};
static const float W[Q] = {4.f / 9, 1.f / 9, 1.f / 9, 1.f / 9, 1.f / 9,
                           1.f / 36, 1.f / 36, 1.f / 36, 1.f / 36};

static inline int wrap(int i, int n) { return i < 0 ? i + n : (i >= n ? i - n : i); }

/* row[y] = src[(y - shift) mod ny], shift in {-1, 0, 1}: a row of the pull streaming. */
static inline void gather_row(float *restrict row, const float *restrict src, int shift, int ny)
{
    if (shift == 0) {
        memcpy(row, src, ny * sizeof(float));
    } else if (shift == 1) {
        row[0] = src[ny - 1];
        memcpy(row + 1, src, (ny - 1) * sizeof(float));
    } else {
        memcpy(row, src + 1, (ny - 1) * sizeof(float));
        row[ny - 1] = src[0];
    }
}

/* dst[(y - shift) mod ny] = row[y]: the transpose of gather_row. */
static inline void scatter_row(float *restrict dst, const float *restrict row, int shift, int ny)
{
    if (shift == 0) {
        memcpy(dst, row, ny * sizeof(float));
    } else if (shift == 1) {
        dst[ny - 1] = row[0];
        memcpy(dst, row + 1, (ny - 1) * sizeof(float));
    } else {
        memcpy(dst + 1, row, (ny - 1) * sizeof(float));
        dst[0] = row[ny - 1];
    }
}

/* Density deviation and velocity at node y of a row's streamed populations h. */
static inline void node_moments(int ny, const float h[Q][ny], int y, float *drho, float *ux,
                                float *uy)
{
    const float d = h[0][y] + h[1][y] + h[2][y] + h[3][y] + h[4][y] + h[5][y] + h[6][y]
                    + h[7][y] + h[8][y];
    const float jx = h[1][y] - h[3][y] + h[5][y] - h[6][y] - h[7][y] + h[8][y];
    const float jy = h[2][y] - h[4][y] + h[5][y] + h[6][y] - h[7][y] - h[8][y];
    const float inv_rho = 1.0f / (d + 1.0f);
    *drho = d;
    *ux = jx * inv_rho;
    *uy = jy * inv_rho;
}

/* One fused pull-stream + collide step, src -> dst, row by row: each row's streamed
 * populations are gathered into an L1-resident buffer, then the collision runs as plane
 * arithmetic over the row (vectorised), its output written straight to dst. */
static void step(const float *restrict src, float *restrict dst, int nx, int ny, float tau)
{
    const size_t plane = (size_t)nx * ny;
    const float omega = 1.0f / tau;
#pragma omp parallel for schedule(static)
    for (int x = 0; x < nx; ++x) {
        float h[Q][ny], drho[ny], ux[ny], uy[ny];
        for (int i = 0; i < Q; ++i)
            gather_row(h[i], src + i * plane + (size_t)wrap(x - CX[i], nx) * ny, CY[i], ny);
        for (int y = 0; y < ny; ++y)
            node_moments(ny, (const float (*)[ny])h, y, &drho[y], &ux[y], &uy[y]);
        for (int i = 0; i < Q; ++i) {
            float *restrict out = dst + i * plane + (size_t)x * ny;
            const float cx = CX[i], cy = CY[i], w = W[i];
            for (int y = 0; y < ny; ++y) {
                const float rho = drho[y] + 1.0f;
                const float cu = cx * ux[y] + cy * uy[y];
                const float usq = ux[y] * ux[y] + uy[y] * uy[y];
                const float heq = w * (drho[y] + rho * (3.f * cu + 4.5f * cu * cu - 1.5f * usq));
                out[y] = h[i][y] - omega * (h[i][y] - heq);
            }
        }
    }
}

/* The adjoint of `step` at state src: lam_out = dL/d(dst) -> lam_in = dL/d(src), row by row
 * as the forward (the row's streamed populations re-gathered, the node sums A, V, T and the
 * transpose as plane arithmetic), each dL/dh_i row scattered back along the streaming;
 * returns the step's dL/dtau. */
static double step_adjoint(const float *restrict src, const float *restrict lam_out,
                           float *restrict lam_in, int nx, int ny, float tau)
{
    const size_t plane = (size_t)nx * ny;
    const float omega = 1.0f / tau;
    double dtau = 0.0;
#pragma omp parallel for schedule(static) reduction(+ : dtau)
    for (int x = 0; x < nx; ++x) {
        float h[Q][ny], back[ny];
        float base[ny], gx[ny], gy[ny];
        const float *l[Q];
        for (int i = 0; i < Q; ++i) {
            gather_row(h[i], src + i * plane + (size_t)wrap(x - CX[i], nx) * ny, CY[i], ny);
            l[i] = lam_out + i * plane + (size_t)x * ny;
        }
        float dtau_row = 0.f;
        for (int y = 0; y < ny; ++y) {
            float d, vx_, vy_;
            node_moments(ny, (const float (*)[ny])h, y, &d, &vx_, &vy_);
            /* A, V, T of w l (c_x c_y = +1 for 5, 7 and -1 for 6, 8) */
            const float l0 = W[0] * l[0][y], l1 = W[1] * l[1][y], l2 = W[2] * l[2][y];
            const float l3 = W[3] * l[3][y], l4 = W[4] * l[4][y], l5 = W[5] * l[5][y];
            const float l6 = W[6] * l[6][y], l7 = W[7] * l[7][y], l8 = W[8] * l[8][y];
            const float a = l0 + l1 + l2 + l3 + l4 + l5 + l6 + l7 + l8;
            const float vx = l1 - l3 + l5 - l6 - l7 + l8, vy = l2 - l4 + l5 + l6 - l7 - l8;
            const float txx = l1 + l3 + l5 + l6 + l7 + l8, tyy = l2 + l4 + l5 + l6 + l7 + l8;
            const float txy = l5 - l6 + l7 - l8;
            const float usq = vx_ * vx_ + vy_ * vy_;
            const float tux = txx * vx_ + txy * vy_, tuy = txy * vx_ + tyy * vy_;
            const float q = 3.f * (vx * vx_ + vy * vy_) + 4.5f * (vx_ * tux + vy_ * tuy)
                            - 1.5f * usq * a;
            gx[y] = 3.f * vx + 9.f * tux - 3.f * a * vx_;
            gy[y] = 3.f * vy + 9.f * tuy - 3.f * a * vy_;
            base[y] = a + q - gx[y] * vx_ - gy[y] * vy_;
            /* sum l_i (h_i - h_eq,i), with sum l_i h_eq,i = A drho + rho Q from the node sums */
            float lh = 0.f;
            for (int i = 0; i < Q; ++i)
                lh += l[i][y] * h[i][y];
            dtau_row += lh - (a * d + (d + 1.0f) * q);
        }
        for (int i = 0; i < Q; ++i) {
            const float cx = CX[i], cy = CY[i];
            for (int y = 0; y < ny; ++y)
                back[y] = (1.f - omega) * l[i][y] + omega * (base[y] + gx[y] * cx + gy[y] * cy);
            scatter_row(lam_in + i * plane + (size_t)wrap(x - CX[i], nx) * ny, back, CY[i], ny);
        }
        dtau += dtau_row;
    }
    return dtau / ((double)tau * tau);
}

/* `steps` forward steps from g (overwritten with the final state); work: one state. */
void lattice_forward(float *g, float *work, int nx, int ny, int steps, float tau)
{
    const size_t n = (size_t)Q * nx * ny;
    for (int t = 0; t < steps; ++t) {
        step(g, work, nx, ny, tau);
        float *tmp = g; g = work; work = tmp;
    }
    if (steps % 2) memcpy(work, g, n * sizeof(float));  /* final state back in the caller's g */
}

/* dL/dtau and dL/dg0 (into lam) of L = sum g_T^2 over `steps` steps from g0, checkpointed in
 * segments of `segment` steps: a forward pass keeps the state at each segment start
 * (checkpoints: steps / segment states), then each segment, last first, is recomputed keeping
 * every state after its first (stack: segment - 1 states, at least 1) and the adjoint runs
 * back over it. Returns dL/dtau; *loss gets L. steps must be a multiple of segment. */
double lattice_gradient(const float *g0, float *lam, float *lam_work, float *checkpoints,
                        float *stack, int nx, int ny, int steps, int segment, float tau,
                        double *loss)
{
    const size_t n = (size_t)Q * nx * ny;
    const int segments = steps / segment;
    /* forward: segment-start states, then the final state in lam_work */
    memcpy(checkpoints, g0, n * sizeof(float));
    for (int s = 0; s < segments; ++s) {
        const float *from = checkpoints + (size_t)s * n;
        float *to = s + 1 < segments ? checkpoints + (size_t)(s + 1) * n : lam_work;
        float *a = stack, *b = stack + (segment > 2 ? n : 0);
        for (int t = 0; t < segment; ++t) {
            float *dst = t == segment - 1 ? to : (t % 2 ? b : a);
            step(t == 0 ? from : (t % 2 ? a : b), dst, nx, ny, tau);
        }
    }
    double total = 0.0;
    for (size_t k = 0; k < n; ++k) {
        total += (double)lam_work[k] * lam_work[k];
        lam[k] = 2.f * lam_work[k];
    }
    *loss = total;
    double dtau = 0.0;
    for (int s = segments - 1; s >= 0; --s) {
        /* recompute: the state at the segment's step t >= 1 into stack[t - 1] */
        const float *start = checkpoints + (size_t)s * n;
        for (int t = 1; t < segment; ++t)
            step(t == 1 ? start : stack + (size_t)(t - 2) * n, stack + (size_t)(t - 1) * n,
                 nx, ny, tau);
        for (int t = segment - 1; t >= 0; --t) {
            const float *state = t == 0 ? start : stack + (size_t)(t - 1) * n;
            dtau += step_adjoint(state, lam, lam_work, nx, ny, tau);
            float *tmp = lam; lam = lam_work; lam_work = tmp;
        }
    }
    if (steps % 2) memcpy(lam_work, lam, n * sizeof(float));  /* dL/dg0 in the caller's lam */
    return dtau;
}

/* The adjoint pass alone over one state, `steps` times (its arithmetic and the L3-resident
 * traffic of a state, lam and lam_work, without reading a stack of states from memory);
 * returns the summed dL/dtau. */
double lattice_adjoint_in_cache(const float *state, float *lam, float *lam_work, int nx, int ny,
                                int steps, float tau)
{
    double dtau = 0.0;
    for (int t = 0; t < steps; ++t) {
        dtau += step_adjoint(state, lam, lam_work, nx, ny, tau);
        float *tmp = lam; lam = lam_work; lam_work = tmp;
    }
    return dtau;
}
