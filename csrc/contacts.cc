/* The contact forces of a DEM step and their transpose, for jax.custom_vjp; the JAX reference
 * is granjax.dem.model._all_forces (_pair_inputs, _wall_inputs, contact_law over pairs and
 * wall slots, _partner_torque, the segment sum over both ends of every pair and the sum over
 * wall slots).
 *
 * Forward:
 *   pairs (threads over pairs, each writes its own slot): for listed pair p = (i, j) =
 *   (idx[1], idx[0]), j < N, the branch x_j - x_i, normal, overlap, lever arms, the relative
 *   velocity of the contact point, m_eff and a', then the law (contact_law.h); the pair's
 *   new springs, its force F on i, torque on i and torque (a_j n) x F - T_roll on j.
 *   walls (threads over grains): slot k of grain i from the wall geometry computed in JAX
 *   (granjax.dem.walls.wall_geometry: normal, distance, wall velocity), m_eff = m_i,
 *   a' = arm = distance, with the wall restitution and friction.
 *   per-grain sum (one thread, in a fixed order: pair by pair in pair order, i's side then
 *   j's, then each grain's wall sum in grain order), so the result is the same bit for bit
 *   on any number of threads; on one thread (small work) each pair's row is added as it is
 *   made, on many the rows and touching flags are written first and summed after.
 * Transpose: the same passes backwards. Each pair and each grain's wall slots write their
 * cotangents to their own slot (threads), then one thread adds the pairs' shares to both
 * grains and sums the parameter cotangents, in pair order then grain order.
 *
 * Operands (same leading batch members, vmap's broadcast_all): position, velocity (N, D),
 * omega (N, A), radius, mass (N), idx (2, P) int32 (padding N), pair spring (P, D), pair
 * rolling (P, D) | placeholder, wall normal (N, S, D), wall distance (N, S), wall velocity
 * (N, S, D), wall spring (N, S, D), wall rolling (N, S, D) | placeholder, parameters (9):
 * k_n, e, mu_p, e_wall, mu_wall, k_t / k_n, gamma_t / gamma_n, mu_r, gamma_r / gamma_n.
 * Results: force (N, D), torque (N, A), new pair spring, pair rolling, wall spring, wall
 * rolling (placeholders of 0 elements without rolling). Attributes: dim, rolling, dt [s]. */
#include <cstdint>
#include <vector>

#include "contact_law.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace granjax::contacts {

constexpr int kParams = 9;

template <class T>
struct Family {
    LawParams<T> pair, wall;
    Damping<T> pair_damping, wall_damping;
};

template <class T>
inline Family<T> families(const T *q) {
    Family<T> f;
    f.pair = {q[0], q[1], q[2], q[5], q[6], q[7], q[8]};
    f.wall = {q[0], q[3], q[4], q[5], q[6], q[7], q[8]};
    f.pair_damping = damping_of(f.pair);
    f.wall_damping = damping_of(f.wall);
    return f;
}

/* Threads only where there is much work (results do not depend on it). The paper's 3D
 * column (19,406 pair slots) runs on one: 1.5 ms a call, where two threads took 36 ms on
 * this shared 2-core machine at load 4.5 (each of the three barriers waits for a thread
 * that another job has descheduled) and 1.2 ms at best. */
constexpr int64_t kParallelWork = int64_t(1) << 17;

/* Per-call scratch, kept between calls on the calling thread: a fresh vector each call
 * zeroed ~1.5 MB and took its page faults on the paper column, ~10 % of the kernel. Only
 * the rows of touching pairs (flagged) are written and read, so nothing needs zeroing. */
template <class T, int Tag>
T *scratch(int64_t count) {
    thread_local std::vector<T> buffer;
    if (buffer.size() < size_t(count)) buffer.resize(size_t(count));
    return buffer.data();
}

/* The per-member views of the operands. */
template <int D, class T>
struct Grains {
    static constexpr int A = kAngular<D>;
    const T *x, *v, *w, *r, *m;
    const int32_t *idx;
    const T *spring, *rolling, *normal, *distance, *wall_velocity, *wall_spring, *wall_rolling;
    const T *q;
    int64_t n, pairs, slots;
};

template <int D, class T>
inline Grains<D, T> member(const Grains<D, T> &g, int64_t b) {
    constexpr int A = kAngular<D>;
    const int64_t n = g.n, P = g.pairs, S = g.slots;
    Grains<D, T> o = g;
    o.x = g.x + b * n * D;
    o.v = g.v + b * n * D;
    o.w = g.w + b * n * A;
    o.r = g.r + b * n;
    o.m = g.m + b * n;
    o.idx = g.idx + b * 2 * P;
    o.spring = g.spring + b * P * D;
    o.rolling = g.rolling ? g.rolling + b * P * D : nullptr;
    o.normal = g.normal + b * n * S * D;
    o.distance = g.distance + b * n * S;
    o.wall_velocity = g.wall_velocity + b * n * S * D;
    o.wall_spring = g.wall_spring + b * n * S * D;
    o.wall_rolling = g.wall_rolling ? g.wall_rolling + b * n * S * D : nullptr;
    o.q = g.q + b * kParams;
    return o;
}

/* _pair_inputs for pair p = (i, j), plus what its transpose needs */
template <int D, class T>
struct PairGeometry {
    T branch[D], dist, arm_j, big_omega[D == 2 ? 1 : 3];
    int64_t i, j;
};

template <int D, bool Rolling, class T>
inline bool pair_inputs(const Grains<D, T> &g, int64_t p, ContactIn<D, T> &in,
                        PairGeometry<D, T> &geo) {
    constexpr int A = kAngular<D>;
    geo.j = g.idx[p];
    geo.i = g.idx[g.pairs + p];
    if (geo.j >= g.n || geo.i >= g.n || geo.j < 0 || geo.i < 0) return false;
    const int64_t i = geo.i, j = geo.j;
    for (int a = 0; a < D; ++a) geo.branch[a] = g.x[j * D + a] - g.x[i * D + a];
    /* Most listed pairs are apart (the skin): reject them on the squared distance, before
     * the square root and the divisions. The margin (16 ulps of the squared reach) keeps the
     * test exact: every pair it rejects has (r_i + r_j) - sqrt(d2) <= 0 in T's rounding, so
     * the pairs kept and their results are those of the reference bit for bit. */
    const T d2 = dot<D>(geo.branch, geo.branch), reach = g.r[i] + g.r[j];
    if (d2 > reach * reach * (T(1) + T(16) * std::numeric_limits<T>::epsilon())) return false;
    geo.dist = std::sqrt(d2);
    for (int a = 0; a < D; ++a) in.normal[a] = geo.branch[a] / geo.dist;
    in.overlap = (g.r[i] + g.r[j]) - geo.dist;
    if (!(in.overlap > T(0))) return false;
    in.arm = g.r[i] - T(0.5) * in.overlap;
    geo.arm_j = g.r[j] - T(0.5) * in.overlap;
    for (int a = 0; a < A; ++a)
        geo.big_omega[a] = in.arm * g.w[i * A + a] + geo.arm_j * g.w[j * A + a];
    T spin[D];
    omega_cross<D, T>(geo.big_omega, in.normal, spin);
    for (int a = 0; a < D; ++a)
        in.velocity[a] = g.v[i * D + a] - g.v[j * D + a] + spin[a];
    in.effective_mass = g.m[i] * g.m[j] / (g.m[i] + g.m[j]);
    for (int a = 0; a < D; ++a) in.spring[a] = g.spring[p * D + a];
    if constexpr (Rolling) {
        in.rolling_radius = in.arm * geo.arm_j / (in.arm + geo.arm_j);
        for (int a = 0; a < A; ++a) in.omega[a] = g.w[i * A + a] - g.w[j * A + a];
        for (int a = 0; a < D; ++a) in.rolling[a] = g.rolling[p * D + a];
    }
    return true;
}

/* _wall_inputs for slot k of grain i */
template <int D, bool Rolling, class T>
inline bool wall_inputs(const Grains<D, T> &g, int64_t i, int64_t k, ContactIn<D, T> &in,
                        T *big_omega) {
    constexpr int A = kAngular<D>;
    const int64_t s = i * g.slots + k;
    const T distance = g.distance[s];
    in.overlap = g.r[i] - distance;
    if (!(in.overlap > T(0))) return false;
    for (int a = 0; a < D; ++a) in.normal[a] = g.normal[s * D + a];
    in.arm = distance;
    for (int a = 0; a < A; ++a) big_omega[a] = distance * g.w[i * A + a];
    T spin[D];
    omega_cross<D, T>(big_omega, in.normal, spin);
    for (int a = 0; a < D; ++a)
        in.velocity[a] = g.v[i * D + a] - g.wall_velocity[s * D + a] + spin[a];
    in.effective_mass = g.m[i];
    for (int a = 0; a < D; ++a) in.spring[a] = g.wall_spring[s * D + a];
    if constexpr (Rolling) {
        in.rolling_radius = distance;
        for (int a = 0; a < A; ++a) in.omega[a] = g.w[i * A + a];
        for (int a = 0; a < D; ++a) in.rolling[a] = g.wall_rolling[s * D + a];
    }
    return true;
}

/* the forward kernel's outputs of one member */
template <int D, class T>
struct Forces {
    T *force, *torque, *spring, *rolling, *wall_spring, *wall_rolling;
};

template <int D, class T>
inline Forces<D, T> member(const Forces<D, T> &o, int64_t b, int64_t n, int64_t P, int64_t S) {
    constexpr int A = kAngular<D>;
    return {o.force + b * n * D, o.torque + b * n * A, o.spring + b * P * D,
            o.rolling ? o.rolling + b * P * D : nullptr, o.wall_spring + b * n * S * D,
            o.wall_rolling ? o.wall_rolling + b * n * S * D : nullptr};
}

/* One pair's row: its force on i (D), torque on i (A), torque on j (A); its new springs
 * written in place. False (springs zeroed, row untouched) for a pair apart or padding. */
template <int D, bool Rolling, class T>
inline bool pair_row(const Grains<D, T> &g, const Forces<D, T> &out, const Family<T> &f,
                     int64_t p, T dt, T *rw, int64_t &i, int64_t &j) {
    constexpr int A = kAngular<D>;
    ContactIn<D, T> in;
    PairGeometry<D, T> geo;
    if (!pair_inputs<D, Rolling, T>(g, p, in, geo)) {
        for (int a = 0; a < D; ++a) out.spring[p * D + a] = T(0);
        if constexpr (Rolling) for (int a = 0; a < D; ++a) out.rolling[p * D + a] = T(0);
        return false;
    }
    i = geo.i;
    j = geo.j;
    Tape<D, T> tape;
    evaluate<D, Rolling, T>(in, f.pair, f.pair_damping, dt, tape);
    T lever_j[D], torque_j[A];
    for (int a = 0; a < D; ++a) {
        out.spring[p * D + a] = tape.spring[a];
        if constexpr (Rolling) out.rolling[p * D + a] = tape.rolling[a];
        lever_j[a] = geo.arm_j * in.normal[a];
        rw[a] = tape.force[a];
    }
    cross<D, T>(lever_j, tape.force, torque_j);
    for (int a = 0; a < A; ++a) {
        if constexpr (Rolling) torque_j[a] -= tape.rolling_torque[a];
        rw[D + a] = tape.torque[a];
        rw[D + A + a] = torque_j[a];
    }
    return true;
}

/* a pair's row into the per-grain sums: i's side, then j's */
template <int D, class T>
inline void add_pair_row(const Forces<D, T> &out, int64_t i, int64_t j, const T *rw) {
    constexpr int A = kAngular<D>;
    for (int a = 0; a < D; ++a) out.force[i * D + a] += rw[a];
    for (int a = 0; a < A; ++a) out.torque[i * A + a] += rw[D + a];
    for (int a = 0; a < D; ++a) out.force[j * D + a] -= rw[a];
    for (int a = 0; a < A; ++a) out.torque[j * A + a] += rw[D + A + a];
}

/* grain i's wall slots summed into sum (D force, A torque), their springs written */
template <int D, bool Rolling, class T>
inline void wall_row(const Grains<D, T> &g, const Forces<D, T> &out, const Family<T> &f,
                     int64_t i, T dt, T *sum) {
    constexpr int A = kAngular<D>;
    for (int a = 0; a < D + A; ++a) sum[a] = T(0);
    for (int64_t k = 0; k < g.slots; ++k) {
        const int64_t s = i * g.slots + k;
        ContactIn<D, T> in;
        T big_omega[A];
        if (!wall_inputs<D, Rolling, T>(g, i, k, in, big_omega)) {
            for (int a = 0; a < D; ++a) out.wall_spring[s * D + a] = T(0);
            if constexpr (Rolling) for (int a = 0; a < D; ++a) out.wall_rolling[s * D + a] = T(0);
            continue;
        }
        Tape<D, T> tape;
        evaluate<D, Rolling, T>(in, f.wall, f.wall_damping, dt, tape);
        for (int a = 0; a < D; ++a) {
            out.wall_spring[s * D + a] = tape.spring[a];
            if constexpr (Rolling) out.wall_rolling[s * D + a] = tape.rolling[a];
            sum[a] += tape.force[a];
        }
        for (int a = 0; a < A; ++a) sum[D + a] += tape.torque[a];
    }
}

/* The per-grain sums run in one fixed order, pair by pair (i's side, then j's) in pair
 * order, then every grain's wall sum in grain order, so the result is the same bit for bit
 * on one thread or many. One thread (small work: the paper's column) adds each pair's row
 * as it is made; many threads write rows and flags first and one thread adds them after. */
template <int D, bool Rolling, class T>
void contact_forces(const Grains<D, T> &all, const Forces<D, T> &out_all, int64_t nb, T dt) {
    constexpr int A = kAngular<D>;
    const int64_t n = all.n, P = all.pairs, S = all.slots;
    constexpr int row = D + 2 * A;
    std::vector<Family<T>> fams(nb);
    for (int64_t b = 0; b < nb; ++b) fams[b] = families(all.q + b * kParams);
    const bool threaded = nb * (P + n * S) > kParallelWork;
    if (!threaded) {
        for (int64_t b = 0; b < nb; ++b) {
            const Grains<D, T> g = member(all, b);
            const Forces<D, T> out = member(out_all, b, n, P, S);
            for (int64_t k = 0; k < n * D; ++k) out.force[k] = T(0);
            for (int64_t k = 0; k < n * A; ++k) out.torque[k] = T(0);
            T rw[row], sum[D + A];
            int64_t pi = 0, pj = 0;
            for (int64_t p = 0; p < P; ++p)
                if (pair_row<D, Rolling, T>(g, out, fams[b], p, dt, rw, pi, pj))
                    add_pair_row<D, T>(out, pi, pj, rw);
            for (int64_t i = 0; i < n; ++i) {
                wall_row<D, Rolling, T>(g, out, fams[b], i, dt, sum);
                for (int a = 0; a < D; ++a) out.force[i * D + a] += sum[a];
                for (int a = 0; a < A; ++a) out.torque[i * A + a] += sum[D + a];
            }
        }
        return;
    }
    T *pair_rows = scratch<T, 0>(nb * P * row), *wall_rows = scratch<T, 1>(nb * n * (D + A));
    uint8_t *touching = scratch<uint8_t, 2>(nb * P);
#pragma omp parallel for collapse(2) schedule(static)
    for (int64_t b = 0; b < nb; ++b)
        for (int64_t p = 0; p < P; ++p) {
            int64_t i, j;
            touching[b * P + p] = pair_row<D, Rolling, T>(
                member(all, b), member(out_all, b, n, P, S), fams[b], p, dt,
                pair_rows + (b * P + p) * row, i, j);
        }
#pragma omp parallel for collapse(2) schedule(static)
    for (int64_t b = 0; b < nb; ++b)
        for (int64_t i = 0; i < n; ++i)
            wall_row<D, Rolling, T>(member(all, b), member(out_all, b, n, P, S), fams[b], i,
                                    dt, wall_rows + (b * n + i) * (D + A));
#pragma omp parallel for schedule(static)
    for (int64_t b = 0; b < nb; ++b) {
        const int32_t *idx = all.idx + b * 2 * P;
        const Forces<D, T> out = member(out_all, b, n, P, S);
        for (int64_t k = 0; k < n * D; ++k) out.force[k] = T(0);
        for (int64_t k = 0; k < n * A; ++k) out.torque[k] = T(0);
        const T *rows = pair_rows + b * P * row;
        const uint8_t *on = touching + b * P;
        for (int64_t p = 0; p < P; ++p)
            if (on[p]) add_pair_row<D, T>(out, idx[P + p], idx[p], rows + p * row);
        const T *walls = wall_rows + b * n * (D + A);
        for (int64_t i = 0; i < n; ++i) {
            for (int a = 0; a < D; ++a) out.force[i * D + a] += walls[i * (D + A) + a];
            for (int a = 0; a < A; ++a) out.torque[i * A + a] += walls[i * (D + A) + D + a];
        }
    }
}

/* the transpose's outputs of one member */
template <int D, class T>
struct Cotangents {
    T *x, *v, *w, *r, *m, *spring, *rolling, *normal, *distance, *wall_velocity, *wall_spring,
        *wall_rolling, *q;
};

template <class T>
inline void add(T *q, const LawParams<T> &p, bool wall) {
    q[0] += p.normal_stiffness;
    q[wall ? 3 : 1] += p.restitution;
    q[wall ? 4 : 2] += p.friction;
    q[5] += p.stiffness_ratio;
    q[6] += p.tangential_damping_ratio;
    q[7] += p.rolling_friction;
    q[8] += p.rolling_damping_ratio;
}

template <int D, bool Rolling, class T>
void contact_forces_adjoint(const Grains<D, T> &all, const T *force_cot_all,
                            const T *torque_cot_all, const T *spring_cot_all,
                            const T *rolling_cot_all, const T *wall_spring_cot_all,
                            const T *wall_rolling_cot_all, const Cotangents<D, T> &out_all,
                            int64_t nb, T dt) {
    constexpr int A = kAngular<D>;
    const int64_t n = all.n, P = all.pairs, S = all.slots;
    /* per pair: the branch's (D), the relative velocity's (D), omega_i's, omega_j's (A),
     * r_i, r_j, m_i, m_j, and the 7 law parameters' cotangents */
    constexpr int row = 2 * D + 2 * A + 4 + 7;
    T *pair_rows = scratch<T, 3>(nb * P * row), *wall_params = scratch<T, 4>(nb * n * 7);
    uint8_t *touching = scratch<uint8_t, 5>(nb * P);
    std::vector<Family<T>> fams(nb);
    for (int64_t b = 0; b < nb; ++b) fams[b] = families(all.q + b * kParams);
#pragma omp parallel for schedule(static) if (nb * P > kParallelWork)
    for (int64_t t = 0; t < nb * P; ++t) {
        const int64_t b = t / P, p = t % P;
        const Grains<D, T> g = member(all, b);
        const T *fc = force_cot_all + b * n * D, *tc = torque_cot_all + b * n * A;
        T *bspring_out = out_all.spring + b * P * D;
        T *brolling_out = Rolling ? out_all.rolling + b * P * D : nullptr;
        T *rw = pair_rows + t * row;
        ContactIn<D, T> in;
        PairGeometry<D, T> geo;
        touching[t] = pair_inputs<D, Rolling, T>(g, p, in, geo);
        if (!touching[t]) {
            for (int a = 0; a < D; ++a) bspring_out[p * D + a] = T(0);
            if constexpr (Rolling) for (int a = 0; a < D; ++a) brolling_out[p * D + a] = T(0);
            continue;
        }
        for (int a = 0; a < row; ++a) rw[a] = T(0);
        const int64_t i = geo.i, j = geo.j;
        const Family<T> &f = fams[b];
        Tape<D, T> tape;
        evaluate<D, Rolling, T>(in, f.pair, f.pair_damping, dt, tape);
        /* the cotangents of F (on i, -F on j), of T_i, and of T_j = (a_j n) x F - T_roll */
        T bforce[D], lever_j[D], blever_j[D] = {}, brt[A];
        const T *btorque_j = tc + j * A;
        for (int a = 0; a < D; ++a) {
            bforce[a] = fc[i * D + a] - fc[j * D + a];
            lever_j[a] = geo.arm_j * in.normal[a];
        }
        for (int a = 0; a < A; ++a) brt[a] = -btorque_j[a];
        cross_reverse<D, T>(lever_j, tape.force, btorque_j, blever_j, bforce);
        ContactIn<D, T> bin;
        clear(bin);
        LawParams<T> bp;
        clear(bp);
        T barm_j = dot<D>(blever_j, in.normal);
        for (int a = 0; a < D; ++a) bin.normal[a] += geo.arm_j * blever_j[a];
        const T zero_spring[D] = {};
        reverse<D, Rolling, T>(in, f.pair, f.pair_damping, dt, tape, bforce, tc + i * A, brt,
                               spring_cot_all + (b * P + p) * D,
                               Rolling ? rolling_cot_all + (b * P + p) * D : zero_spring,
                               bin, bp);
        for (int a = 0; a < D; ++a) {
            bspring_out[p * D + a] = bin.spring[a];
            if constexpr (Rolling) brolling_out[p * D + a] = bin.rolling[a];
        }
        /* back through _pair_inputs */
        T *bbranch = rw, *bvel = rw + D, *bw_i = rw + 2 * D, *bw_j = rw + 2 * D + A;
        T &br_i = rw[2 * D + 2 * A], &br_j = rw[2 * D + 2 * A + 1];
        T &bm_i = rw[2 * D + 2 * A + 2], &bm_j = rw[2 * D + 2 * A + 3];
        T barm_i = bin.arm;
        const T *w_i = g.w + i * A, *w_j = g.w + j * A;
        if constexpr (Rolling) {
            const T sum = in.arm + geo.arm_j;
            barm_i += bin.rolling_radius * geo.arm_j * geo.arm_j / (sum * sum);
            barm_j += bin.rolling_radius * in.arm * in.arm / (sum * sum);
            for (int a = 0; a < A; ++a) {
                bw_i[a] += bin.omega[a];
                bw_j[a] -= bin.omega[a];
            }
        }
        const T m_sum = g.m[i] + g.m[j];
        bm_i += bin.effective_mass * g.m[j] * g.m[j] / (m_sum * m_sum);
        bm_j += bin.effective_mass * g.m[i] * g.m[i] / (m_sum * m_sum);
        T bbig[A] = {};
        for (int a = 0; a < D; ++a) bvel[a] = bin.velocity[a];
        omega_cross_reverse<D, T>(geo.big_omega, in.normal, bin.velocity, bbig, bin.normal);
        for (int a = 0; a < A; ++a) {
            bw_i[a] += in.arm * bbig[a];
            bw_j[a] += geo.arm_j * bbig[a];
            barm_i += bbig[a] * w_i[a];
            barm_j += bbig[a] * w_j[a];
        }
        const T boverlap = bin.overlap - T(0.5) * (barm_i + barm_j);
        br_i += barm_i + boverlap;
        br_j += barm_j + boverlap;
        /* n = branch / dist, dist = |branch| */
        const T bdist = -boverlap - dot<D>(bin.normal, in.normal) / geo.dist;
        for (int a = 0; a < D; ++a)
            bbranch[a] = bin.normal[a] / geo.dist + bdist * in.normal[a];
        T *q = rw + 2 * D + 2 * A + 4;
        q[0] = bp.normal_stiffness;
        q[1] = bp.restitution;
        q[2] = bp.friction;
        q[3] = bp.stiffness_ratio;
        q[4] = bp.tangential_damping_ratio;
        q[5] = bp.rolling_friction;
        q[6] = bp.rolling_damping_ratio;
    }
#pragma omp parallel for schedule(static) if (nb * n * S > kParallelWork)
    for (int64_t t = 0; t < nb * n; ++t) {
        const int64_t b = t / n, i = t % n;
        const Grains<D, T> g = member(all, b);
        const T *fc = force_cot_all + (b * n + i) * D, *tc = torque_cot_all + (b * n + i) * A;
        T *bx = out_all.x + t * D, *bv = out_all.v + t * D, *bw = out_all.w + t * A;
        T &br = out_all.r[t], &bm = out_all.m[t];
        T *q = wall_params + t * 7;
        for (int a = 0; a < D; ++a) bx[a] = bv[a] = T(0);
        for (int a = 0; a < A; ++a) bw[a] = T(0);
        for (int a = 0; a < 7; ++a) q[a] = T(0);
        br = bm = T(0);
        const Family<T> &f = fams[b];
        for (int64_t k = 0; k < S; ++k) {
            const int64_t s = (b * n + i) * S + k;
            T *bnormal = out_all.normal + s * D, *bwv = out_all.wall_velocity + s * D;
            T *bws = out_all.wall_spring + s * D;
            T *bwr = Rolling ? out_all.wall_rolling + s * D : nullptr;
            T &bdistance = out_all.distance[s];
            ContactIn<D, T> in;
            T big_omega[A];
            for (int a = 0; a < D; ++a) bnormal[a] = bwv[a] = bws[a] = T(0);
            if constexpr (Rolling) for (int a = 0; a < D; ++a) bwr[a] = T(0);
            bdistance = T(0);
            if (!wall_inputs<D, Rolling, T>(g, i, k, in, big_omega)) continue;
            Tape<D, T> tape;
            evaluate<D, Rolling, T>(in, f.wall, f.wall_damping, dt, tape);
            ContactIn<D, T> bin;
            clear(bin);
            LawParams<T> bp;
            clear(bp);
            const T zero[D > A ? D : A] = {};
            reverse<D, Rolling, T>(in, f.wall, f.wall_damping, dt, tape, fc, tc, zero,
                                   wall_spring_cot_all + s * D,
                                   Rolling ? wall_rolling_cot_all + s * D : zero, bin, bp);
            for (int a = 0; a < D; ++a) {
                bws[a] = bin.spring[a];
                if constexpr (Rolling) bwr[a] = bin.rolling[a];
            }
            T barm = bin.arm;
            if constexpr (Rolling) {
                barm += bin.rolling_radius;
                for (int a = 0; a < A; ++a) bw[a] += bin.omega[a];
            }
            bm += bin.effective_mass;
            T bbig[A] = {};
            omega_cross_reverse<D, T>(big_omega, in.normal, bin.velocity, bbig, bin.normal);
            for (int a = 0; a < A; ++a) {
                bw[a] += in.arm * bbig[a];
                barm += bbig[a] * g.w[i * A + a];
            }
            for (int a = 0; a < D; ++a) {
                bv[a] += bin.velocity[a];
                bwv[a] = -bin.velocity[a];
                bnormal[a] = bin.normal[a];
            }
            br += bin.overlap;
            bdistance = barm - bin.overlap;
            q[0] += bp.normal_stiffness;
            q[1] += bp.restitution;
            q[2] += bp.friction;
            q[3] += bp.stiffness_ratio;
            q[4] += bp.tangential_damping_ratio;
            q[5] += bp.rolling_friction;
            q[6] += bp.rolling_damping_ratio;
        }
    }
    /* the pairs' shares to both grains and the parameters' sums, in a fixed order */
#pragma omp parallel for schedule(static) if (nb * P > kParallelWork)
    for (int64_t b = 0; b < nb; ++b) {
        const int32_t *idx = all.idx + b * 2 * P;
        T *bx = out_all.x + b * n * D, *bv = out_all.v + b * n * D, *bw = out_all.w + b * n * A;
        T *br = out_all.r + b * n, *bm = out_all.m + b * n, *bq = out_all.q + b * kParams;
        for (int a = 0; a < kParams; ++a) bq[a] = T(0);
        const T *rows = pair_rows + b * P * row;
        const uint8_t *on = touching + b * P;
        for (int64_t p = 0; p < P; ++p) {
            if (!on[p]) continue;  /* a pair apart has zero cotangents */
            const int64_t j = idx[p], i = idx[P + p];
            const T *rw = rows + p * row;
            for (int a = 0; a < D; ++a) {
                bx[i * D + a] -= rw[a];
                bx[j * D + a] += rw[a];
                bv[i * D + a] += rw[D + a];
                bv[j * D + a] -= rw[D + a];
            }
            for (int a = 0; a < A; ++a) {
                bw[i * A + a] += rw[2 * D + a];
                bw[j * A + a] += rw[2 * D + A + a];
            }
            br[i] += rw[2 * D + 2 * A];
            br[j] += rw[2 * D + 2 * A + 1];
            bm[i] += rw[2 * D + 2 * A + 2];
            bm[j] += rw[2 * D + 2 * A + 3];
            const T *q = rw + 2 * D + 2 * A + 4;
            add(bq, LawParams<T>{q[0], q[1], q[2], q[3], q[4], q[5], q[6]}, false);
        }
        const T *wq = wall_params + b * n * 7;
        for (int64_t i = 0; i < n; ++i) {
            const T *q = wq + i * 7;
            add(bq, LawParams<T>{q[0], q[1], q[2], q[3], q[4], q[5], q[6]}, true);
        }
    }
}

}  // namespace granjax::contacts

using namespace granjax::contacts;

namespace {

template <class F>
ffi::Error with_dim_type_rolling(int64_t dim, ffi::DataType dtype, bool rolling, F &&f) {
    if (dim != 2 && dim != 3) return ffi::Error::InvalidArgument("granjax contacts: dim 2 or 3");
    if (dtype != ffi::DataType::F32 && dtype != ffi::DataType::F64)
        return ffi::Error::InvalidArgument("granjax contacts: float32 or float64 only");
    const bool f64 = dtype == ffi::DataType::F64;
    auto r = [&](auto d, auto t) {
        if (rolling) f(d, t, std::true_type{}); else f(d, t, std::false_type{});
    };
    if (dim == 2) {
        if (f64) r(std::integral_constant<int, 2>{}, double{});
        else r(std::integral_constant<int, 2>{}, float{});
    } else {
        if (f64) r(std::integral_constant<int, 3>{}, double{});
        else r(std::integral_constant<int, 3>{}, float{});
    }
    return ffi::Error::Success();
}

template <class T>
const T *optional(const ffi::AnyBuffer &x) {
    return x.element_count() ? x.typed_data<T>() : nullptr;
}

template <class T>
T *optional(ffi::Result<ffi::AnyBuffer> &x) {
    return x->element_count() ? x->typed_data<T>() : nullptr;
}

/* (members, grains, pairs, slots) from radius (..., N), idx (..., 2, P), distance (..., N, S) */
bool sizes(const ffi::AnyBuffer &radius, const ffi::AnyBuffer &idx,
           const ffi::AnyBuffer &distance, int64_t &nb, int64_t &n, int64_t &pairs,
           int64_t &slots) {
    const auto rd = radius.dimensions(), id = idx.dimensions(), dd = distance.dimensions();
    if (rd.size() < 1 || id.size() < 2 || dd.size() < 2) return false;
    n = rd[rd.size() - 1];
    pairs = id[id.size() - 1];
    slots = dd[dd.size() - 1];
    nb = n > 0 ? radius.element_count() / n : 0;
    return n > 0 && idx.element_type() == ffi::DataType::S32;
}

template <int D, class T>
Grains<D, T> grains(const ffi::AnyBuffer &x, const ffi::AnyBuffer &v, const ffi::AnyBuffer &w,
                    const ffi::AnyBuffer &r, const ffi::AnyBuffer &m, const ffi::AnyBuffer &idx,
                    const ffi::AnyBuffer &spring, const ffi::AnyBuffer &rolling,
                    const ffi::AnyBuffer &normal, const ffi::AnyBuffer &distance,
                    const ffi::AnyBuffer &wall_velocity, const ffi::AnyBuffer &wall_spring,
                    const ffi::AnyBuffer &wall_rolling, const ffi::AnyBuffer &q, int64_t n,
                    int64_t pairs, int64_t slots) {
    Grains<D, T> g;
    g.x = x.typed_data<T>();
    g.v = v.typed_data<T>();
    g.w = w.typed_data<T>();
    g.r = r.typed_data<T>();
    g.m = m.typed_data<T>();
    g.idx = idx.typed_data<int32_t>();
    g.spring = spring.typed_data<T>();
    g.rolling = optional<T>(rolling);
    g.normal = normal.typed_data<T>();
    g.distance = distance.typed_data<T>();
    g.wall_velocity = wall_velocity.typed_data<T>();
    g.wall_spring = wall_spring.typed_data<T>();
    g.wall_rolling = optional<T>(wall_rolling);
    g.q = q.typed_data<T>();
    g.n = n;
    g.pairs = pairs;
    g.slots = slots;
    return g;
}

}  // namespace

static ffi::Error ContactForcesImpl(
    ffi::AnyBuffer x, ffi::AnyBuffer v, ffi::AnyBuffer w, ffi::AnyBuffer r, ffi::AnyBuffer m,
    ffi::AnyBuffer idx, ffi::AnyBuffer spring, ffi::AnyBuffer rolling, ffi::AnyBuffer normal,
    ffi::AnyBuffer distance, ffi::AnyBuffer wall_velocity, ffi::AnyBuffer wall_spring,
    ffi::AnyBuffer wall_rolling, ffi::AnyBuffer q, ffi::Result<ffi::AnyBuffer> force,
    ffi::Result<ffi::AnyBuffer> torque, ffi::Result<ffi::AnyBuffer> spring_out,
    ffi::Result<ffi::AnyBuffer> rolling_out, ffi::Result<ffi::AnyBuffer> wall_spring_out,
    ffi::Result<ffi::AnyBuffer> wall_rolling_out, int64_t dim, int64_t rolling_on, double dt) {
    int64_t nb, n, pairs, slots;
    if (!sizes(r, idx, distance, nb, n, pairs, slots))
        return ffi::Error::InvalidArgument("granjax contacts: radius (..., N), idx int32");
    return with_dim_type_rolling(dim, x.element_type(), rolling_on != 0,
                                 [&](auto d, auto type, auto roll) {
        constexpr int D = decltype(d)::value;
        using T = decltype(type);
        const auto g = grains<D, T>(x, v, w, r, m, idx, spring, rolling, normal, distance,
                                    wall_velocity, wall_spring, wall_rolling, q, n, pairs,
                                    slots);
        Forces<D, T> out{force->typed_data<T>(), torque->typed_data<T>(),
                         spring_out->typed_data<T>(), optional<T>(rolling_out),
                         wall_spring_out->typed_data<T>(), optional<T>(wall_rolling_out)};
        contact_forces<D, decltype(roll)::value, T>(g, out, nb, T(dt));
    });
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(GranjaxContactForces, ContactForcesImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // velocity
                                  .Arg<ffi::AnyBuffer>()  // omega
                                  .Arg<ffi::AnyBuffer>()  // radius
                                  .Arg<ffi::AnyBuffer>()  // mass
                                  .Arg<ffi::AnyBuffer>()  // idx
                                  .Arg<ffi::AnyBuffer>()  // pair spring
                                  .Arg<ffi::AnyBuffer>()  // pair rolling
                                  .Arg<ffi::AnyBuffer>()  // wall normal
                                  .Arg<ffi::AnyBuffer>()  // wall distance
                                  .Arg<ffi::AnyBuffer>()  // wall velocity
                                  .Arg<ffi::AnyBuffer>()  // wall spring
                                  .Arg<ffi::AnyBuffer>()  // wall rolling
                                  .Arg<ffi::AnyBuffer>()  // parameters
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attr<int64_t>("dim")
                                  .Attr<int64_t>("rolling")
                                  .Attr<double>("dt"));

static ffi::Error ContactForcesAdjointImpl(
    ffi::AnyBuffer x, ffi::AnyBuffer v, ffi::AnyBuffer w, ffi::AnyBuffer r, ffi::AnyBuffer m,
    ffi::AnyBuffer idx, ffi::AnyBuffer spring, ffi::AnyBuffer rolling, ffi::AnyBuffer normal,
    ffi::AnyBuffer distance, ffi::AnyBuffer wall_velocity, ffi::AnyBuffer wall_spring,
    ffi::AnyBuffer wall_rolling, ffi::AnyBuffer q, ffi::AnyBuffer force_cot,
    ffi::AnyBuffer torque_cot, ffi::AnyBuffer spring_cot, ffi::AnyBuffer rolling_cot,
    ffi::AnyBuffer wall_spring_cot, ffi::AnyBuffer wall_rolling_cot,
    ffi::Result<ffi::AnyBuffer> bx, ffi::Result<ffi::AnyBuffer> bv,
    ffi::Result<ffi::AnyBuffer> bw, ffi::Result<ffi::AnyBuffer> br,
    ffi::Result<ffi::AnyBuffer> bm, ffi::Result<ffi::AnyBuffer> bspring,
    ffi::Result<ffi::AnyBuffer> brolling, ffi::Result<ffi::AnyBuffer> bnormal,
    ffi::Result<ffi::AnyBuffer> bdistance, ffi::Result<ffi::AnyBuffer> bwall_velocity,
    ffi::Result<ffi::AnyBuffer> bwall_spring, ffi::Result<ffi::AnyBuffer> bwall_rolling,
    ffi::Result<ffi::AnyBuffer> bq, int64_t dim, int64_t rolling_on, double dt) {
    int64_t nb, n, pairs, slots;
    if (!sizes(r, idx, distance, nb, n, pairs, slots))
        return ffi::Error::InvalidArgument("granjax contacts: radius (..., N), idx int32");
    return with_dim_type_rolling(dim, x.element_type(), rolling_on != 0,
                                 [&](auto d, auto type, auto roll) {
        constexpr int D = decltype(d)::value;
        using T = decltype(type);
        const auto g = grains<D, T>(x, v, w, r, m, idx, spring, rolling, normal, distance,
                                    wall_velocity, wall_spring, wall_rolling, q, n, pairs,
                                    slots);
        Cotangents<D, T> out{bx->typed_data<T>(), bv->typed_data<T>(), bw->typed_data<T>(),
                             br->typed_data<T>(), bm->typed_data<T>(),
                             bspring->typed_data<T>(), optional<T>(brolling),
                             bnormal->typed_data<T>(), bdistance->typed_data<T>(),
                             bwall_velocity->typed_data<T>(), bwall_spring->typed_data<T>(),
                             optional<T>(bwall_rolling), bq->typed_data<T>()};
        contact_forces_adjoint<D, decltype(roll)::value, T>(
            g, force_cot.typed_data<T>(), torque_cot.typed_data<T>(),
            spring_cot.typed_data<T>(), optional<T>(rolling_cot),
            wall_spring_cot.typed_data<T>(), optional<T>(wall_rolling_cot), out, nb, T(dt));
    });
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(GranjaxContactForcesAdjoint, ContactForcesAdjointImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // the 14 forward operands
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()  // the 6 results' cotangents
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // position, velocity, omega
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // radius, mass
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // pair spring, rolling
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // wall normal, distance, velocity
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // wall spring, rolling
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // parameters
                                  .Attr<int64_t>("dim")
                                  .Attr<int64_t>("rolling")
                                  .Attr<double>("dt"));
