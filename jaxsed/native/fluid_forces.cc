// The fluid's force on each grain (jaxsed.coupling.fluid_forces) as an XLA FFI custom call.
//
// Same formulas and order of operations as the XLA formulation (MODEL.md 4.2–4.4; the Python
// docstrings of jaxsed/coupling.py give the equations): u and ∂u/∂t interpolated linearly
// between the nodes (wall, cell centres, top face), drag c_n (u − v), F_A from the prefix
// integrals of τ̃ and z τ̃ (float64 whatever the run's precision), added mass. The node values
// and the prefix integrals are computed once per call in JAX ([M] arrays); this loop does the
// per-grain look-ups that XLA runs as scalar gathers (benchmarks/RESULTS.md).
#include <algorithm>
#include <cmath>
#include <cstdint>

#include "fluid_grid.h"
#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename T>
struct Fluid {
  const T *z, *vx, *vz, *diameter, *volume, *heights, *centres, *upper, *u_nodes, *du_dt_nodes;
  const int32_t* table;
  const double *faces, *upper64, *t, *slope, *p0, *p1;
  T *fx, *fz;
  T nu, rho_f, c_m, eps2, inv_dz;
  double inv_dz64;
  int32_t table_last, last_cell;
};

template <typename T, bool Stretched, bool AddedMass>
int64_t Grains(const Fluid<T>& a, int64_t lo, int64_t hi) {
  const T nu = a.nu, rho_f = a.rho_f, c_m = a.c_m, eps2 = a.eps2;
  const T inv_dz = a.inv_dz;
  const double inv_dz64 = a.inv_dz64;
  const int32_t table_last = a.table_last, last_cell = a.last_cell;
  const T* __restrict__ z = a.z;
  const T* __restrict__ vx = a.vx;
  const T* __restrict__ vz_ = a.vz;
  const T* __restrict__ diameter = a.diameter;
  const T* __restrict__ volume = a.volume;
  const T* __restrict__ heights = a.heights;
  const T* __restrict__ centres = a.centres;
  const T* __restrict__ upper = a.upper;
  const T* __restrict__ un = a.u_nodes;
  const T* __restrict__ an = a.du_dt_nodes;
  const int32_t* __restrict__ table = a.table;
  const double* __restrict__ faces = a.faces;
  const double* __restrict__ upper64 = a.upper64;
  const double* __restrict__ tt = a.t;
  const double* __restrict__ slope = a.slope;
  const double* __restrict__ p0 = a.p0;
  const double* __restrict__ p1 = a.p1;
  T* __restrict__ fx = a.fx;
  T* __restrict__ fz = a.fz;
#pragma GCC ivdep
  for (int64_t i = lo; i < hi; ++i) {
    const T zn = z[i], d = diameter[i], vz = vz_[i];
    const int32_t cell = jaxsed::CellOf<T>(zn, inv_dz, table, table_last, upper, last_cell,
                                   Stretched);
    const jaxsed::Slip<T> at = jaxsed::SlipAndDrag<T>(zn, vx[i], vz, d, cell, centres, heights,
                                                     un, nu, rho_f, eps2);
    const int32_t lower = at.lower;
    const T w = at.weight, slip = at.slip, c = at.c;
    // F_A: (∫_0^y τ̃, ∫_0^y z' τ̃) at the grain's bottom ya and top yb (coupling.stress_force)
    const double z64 = double(zn), r64 = double(T(0.5) * d);
    const double ya = z64 - r64 > 0.0 ? z64 - r64 : 0.0, yb = z64 + r64;
    const int32_t ka = jaxsed::CellOf<double>(ya, inv_dz64, table, table_last, upper64,
                                      last_cell, Stretched);
    const int32_t kb = jaxsed::CellOf<double>(yb, inv_dz64, table, table_last, upper64,
                                      last_cell, Stretched);
    const double fa = faces[ka], ta = tt[ka], ga = slope[ka], xa = ya - fa;
    const double fb = faces[kb], tb = tt[kb], gb = slope[kb], xb = yb - fb;
    const double a0 = p0[ka] + ta * xa + 0.5 * ga * (xa * xa);
    const double a1 = p1[ka] + fa * ta * xa + 0.5 * (fa * ga + ta) * (xa * xa)
                      + ga * (xa * xa * xa) / 3.0;
    const double b0 = p0[kb] + tb * xb + 0.5 * gb * (xb * xb);
    const double b1 = p1[kb] + fb * tb * xb + 0.5 * (fb * gb + tb) * (xb * xb)
                      + gb * (xb * xb * xb) / 3.0;
    T f = c * slip + T(2.0 * M_PI * ((b1 - a1) - z64 * (b0 - a0)));
    if constexpr (AddedMass) {
      const T g0 = an[lower];
      f = f + c_m * volume[i] * (g0 + w * (an[lower + 1] - g0));
    }
    fx[i] = f;
    fz[i] = -c * vz;
  }
  return 0;
}

constexpr int64_t kGrainBlock = 4096;

template <typename T, ffi::DataType D>
ffi::Error FluidForces(ffi::ThreadPool pool,
                       ffi::Buffer<D> z, ffi::Buffer<D> vx, ffi::Buffer<D> vz,
                       ffi::Buffer<D> diameter, ffi::Buffer<D> volume,
                       ffi::Buffer<D> heights, ffi::Buffer<D> centres, ffi::Buffer<D> upper,
                       ffi::Buffer<D> u_nodes, ffi::Buffer<D> du_dt_nodes,
                       ffi::Buffer<ffi::S32> table, ffi::Buffer<ffi::F64> faces64,
                       ffi::Buffer<ffi::F64> upper64, ffi::Buffer<ffi::F64> t,
                       ffi::Buffer<ffi::F64> slope, ffi::Buffer<ffi::F64> p0,
                       ffi::Buffer<ffi::F64> p1, ffi::Buffer<D> scalars,
                       ffi::ResultBuffer<D> fx_out, ffi::ResultBuffer<D> fz_out,
                       double dz, bool stretched, bool added_mass) {
  const int64_t n = z.element_count(), cells = centres.element_count();
  if (cells < 1 || heights.element_count() != cells + 2 || u_nodes.element_count() != cells + 2 ||
      faces64.element_count() != cells + 1 || p0.element_count() != cells + 1 ||
      table.element_count() < 1 || scalars.element_count() != 4) {
    return ffi::Error::InvalidArgument("jaxsed_fluid_forces: inconsistent shapes");
  }
  Fluid<T> a;
  a.z = z.typed_data(); a.vx = vx.typed_data(); a.vz = vz.typed_data();
  a.diameter = diameter.typed_data(); a.volume = volume.typed_data();
  a.heights = heights.typed_data(); a.centres = centres.typed_data(); a.upper = upper.typed_data();
  a.u_nodes = u_nodes.typed_data(); a.du_dt_nodes = du_dt_nodes.typed_data();
  a.table = table.typed_data(); a.faces = faces64.typed_data(); a.upper64 = upper64.typed_data();
  a.t = t.typed_data(); a.slope = slope.typed_data(); a.p0 = p0.typed_data(); a.p1 = p1.typed_data();
  a.fx = fx_out->typed_data(); a.fz = fz_out->typed_data();
  const T* s = scalars.typed_data();
  a.nu = s[0]; a.rho_f = s[1]; a.c_m = s[2]; a.eps2 = s[3];
  a.inv_dz = T(1.0 / dz); a.inv_dz64 = 1.0 / dz;
  a.table_last = int32_t(table.element_count() - 1);
  a.last_cell = int32_t(cells - 1);
  using Fn = int64_t (*)(const Fluid<T>&, int64_t, int64_t);
  const Fn grains = stretched ? (added_mass ? Grains<T, true, true> : Grains<T, true, false>)
                              : (added_mass ? Grains<T, false, true> : Grains<T, false, false>);
  jaxsed::ParallelBlocks(pool, n, kGrainBlock,
                         [a, grains](int64_t lo, int64_t hi) { return grains(a, lo, hi); });
  return ffi::Error::Success();
}

}  // namespace

#define JAXSED_BIND_FLUID(D)                                                                  \
  ffi::Ffi::Bind()                                                                           \
      .Ctx<ffi::ThreadPool>()                                                                \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                                           \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                                           \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>() \
      .Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>() \
      .Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<D>>()                                    \
      .Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>()                                           \
      .Attr<double>("dz").Attr<bool>("stretched").Attr<bool>("added_mass")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedFluidForcesF32, (FluidForces<float, ffi::F32>),
                              JAXSED_BIND_FLUID(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedFluidForcesF64, (FluidForces<double, ffi::F64>),
                              JAXSED_BIND_FLUID(ffi::F64));
