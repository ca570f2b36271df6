/* One fused lattice-Boltzmann step, f* -> f*': pull streaming, half-way bounce-back and
 * moving walls (stream.h), then the collision through moments (collision.h: BGK or TRT,
 * Guo forcing, the Noble-Torczynski blend), the JAX reference being
 * granjax.lbm.solver.make_fluid's step and granjax.coupling.coupled's fluid step.
 *
 * Row by row (OpenMP threads over rows and batch members): the row's streamed populations
 * are gathered into a buffer that stays in L1, the walls applied there, then the node loop
 * runs as vectorisable plane arithmetic and writes the output row once. One read of the
 * state, one write of the next: the double buffering is XLA's (input and output buffers).
 *
 * Operands, with B leading batch members (vmap, broadcast_all) on every one:
 *   f (Q, *grid), tau (), magic (), smagorinsky (), wall_velocity (D), body_force (D),
 *   force_field (D, *grid) | placeholder, solid_fraction (*grid) | placeholder,
 *   solid_velocity (D, *grid) | placeholder, wall (*grid) uint8 | placeholder;
 * results: f' (Q, *grid) and the streamed populations' moments (moments, *grid) |
 * placeholder (the coupled step reads drho, j and, with LES, Pi at the grains' nodes);
 * attributes q (9 | 19), trt, field_force, solid, les (0 | 1), walls (0 none, 1 fixed,
 * 2 moving), moments (0, 1 + D or K rows: dispatch.h's row_moments).
 * With les, tau is tau0 and each node relaxes with Smagorinsky's tau_eff (collision.h).
 */
#include <cstdint>
#include <vector>

#include "collision.h"
#include "dispatch.h"
#include "stream.h"

namespace granjax {

template <class L, class T, bool TRT, bool FIELD, bool SOLID, bool LES>
void lattice_step(const Grid &grid, int64_t nb, const T *f, const T *tau, const T *magic,
                  const T *smag, const T *uw, const T *body, const T *field, const T *gamma,
                  const T *us, const uint8_t *wall, int walls, T *out, int moment_rows,
                  T *moments) {
    constexpr int Q = L::Q, D = L::D;
    const int64_t N = grid.nodes, len = grid.len;
    const std::vector<uint8_t> row_solid =
        walls ? solid_rows(grid, nb, wall) : std::vector<uint8_t>();
#pragma omp parallel
    {
        std::vector<T> buffer(Q * len);
        T *h[Q];
        for (int i = 0; i < Q; ++i) h[i] = buffer.data() + i * len;
#pragma omp for schedule(static)
        for (int64_t t = 0; t < nb * grid.rows; ++t) {
            const int64_t b = t / grid.rows, r = t % grid.rows, base = r * len;
            streamed_row<L, T>(grid, f + b * Q * N, walls ? wall + b * N : nullptr, uw + b * D,
                               walls, walls ? row_solid.data() + b * grid.rows : nullptr, r, h);
            const T tb = tau[b], mb = magic[b], sb = smag[b];
            T uniform[D];
            for (int a = 0; a < D; ++a) uniform[a] = body[b * D + a];
            const T *fld = FIELD ? field + b * D * N + base : nullptr;
            const T *gm = SOLID ? gamma + b * N + base : nullptr;
            const T *usr = SOLID ? us + b * D * N + base : nullptr;
            T *o = out + b * Q * N + base;
            const T *hr = buffer.data();
#pragma GCC ivdep
            for (int64_t z = 0; z < len; ++z) {
                T hn[Q], F[D], u_solid[D] = {}, g = 0;
                _Pragma("GCC unroll 64")
                for (int i = 0; i < Q; ++i) hn[i] = hr[i * len + z];
                _Pragma("GCC unroll 64")
                for (int a = 0; a < D; ++a) {
                    if constexpr (FIELD) F[a] = fld[a * N + z] + uniform[a];
                    else F[a] = uniform[a];
                }
                if constexpr (SOLID) {
                    g = gm[z];
                    _Pragma("GCC unroll 64")
                    for (int a = 0; a < D; ++a) u_solid[a] = usr[a * N + z];
                }
                Node<L, T> n;
                node_coefficients<L, T, TRT, SOLID, LES>(hn, F, g, u_solid, tb, mb, sb, n);
                _Pragma("GCC unroll 64")
                for (int i = 0; i < Q; ++i) o[i * N + z] = expand<L, T>(hn, n, i);
            }
            if (moment_rows)
                row_moments<L, T>(h, len, moment_rows, N,
                                  moments + b * moment_rows * N + base);
        }
    }
}

}  // namespace granjax

using namespace granjax;

static ffi::Error LatticeStepImpl(ffi::AnyBuffer f, ffi::AnyBuffer tau, ffi::AnyBuffer magic,
                                  ffi::AnyBuffer smagorinsky, ffi::AnyBuffer wall_velocity,
                                  ffi::AnyBuffer body_force, ffi::AnyBuffer force_field,
                                  ffi::AnyBuffer solid_fraction, ffi::AnyBuffer solid_velocity,
                                  ffi::AnyBuffer wall, ffi::Result<ffi::AnyBuffer> out,
                                  ffi::Result<ffi::AnyBuffer> moments, int64_t q, int64_t trt,
                                  int64_t field_force, int64_t solid, int64_t les,
                                  int64_t walls, int64_t moment_rows) {
    Grid grid;
    int64_t nb = 0;
    if (!grid_of(f, (int)q, grid, nb))
        return ffi::Error::InvalidArgument("granjax: populations must be (..., Q, *grid)");
    return with_lattice_and_type(q, f.element_type(), [&](auto lattice, auto type) {
        using L = decltype(lattice);
        using T = decltype(type);
        with_flags(trt, field_force, solid, les,
                   [&](auto TRT, auto FIELD, auto SOLID, auto LES) {
            lattice_step<L, T, decltype(TRT)::value, decltype(FIELD)::value,
                         decltype(SOLID)::value, decltype(LES)::value>(
                grid, nb, f.typed_data<T>(), tau.typed_data<T>(), magic.typed_data<T>(),
                smagorinsky.typed_data<T>(), wall_velocity.typed_data<T>(),
                body_force.typed_data<T>(),
                reinterpret_cast<const T *>(force_field.untyped_data()),
                reinterpret_cast<const T *>(solid_fraction.untyped_data()),
                reinterpret_cast<const T *>(solid_velocity.untyped_data()),
                reinterpret_cast<const uint8_t *>(wall.untyped_data()), (int)walls,
                out->typed_data<T>(), (int)moment_rows,
                reinterpret_cast<T *>(moments->untyped_data()));
        });
    });
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(GranjaxLatticeStep, LatticeStepImpl,
                              ffi::Ffi::Bind()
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
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attr<int64_t>("q")
                                  .Attr<int64_t>("trt")
                                  .Attr<int64_t>("field_force")
                                  .Attr<int64_t>("solid")
                                  .Attr<int64_t>("les")
                                  .Attr<int64_t>("walls")
                                  .Attr<int64_t>("moments"));

/* The velocity sets compiled in, for the test that compares them with granjax's. */
extern "C" int granjax_velocity_set(int q, int *c, double *w, int *opp) {
    auto copy = [&](auto lattice) {
        using L = decltype(lattice);
        for (int i = 0; i < L::Q; ++i) {
            for (int a = 0; a < L::D; ++a) c[i * L::D + a] = L::c[i][a];
            w[i] = L::w[i];
            opp[i] = L::opp[i];
        }
        return L::D;
    };
    if (q == 9) return copy(D2Q9{});
    if (q == 19) return copy(D3Q19{});
    return 0;
}
