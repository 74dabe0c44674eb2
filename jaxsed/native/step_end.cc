// The end of a velocity-Verlet step (jaxsed.step._step_end_xla) as an XLA FFI custom call.
//
// Same formulas and order of operations as the XLA formulation (MODEL.md 6): the accelerations
// a = (F_contact + F_body)/m_eff and α = τ/I, the final half kick v = v½ + a Δt/2, the error
// bits of each grain (state.ErrorCode) and what the step reduces over the grains: the OR of the
// bits and the first grain that has one, the largest |v½|²/h² (h the grain's margin in the
// Verlet list: the share of it the step uses, / Δt, squared), the
// largest overlap and the horizontal force on the immovable bodies, Σ (glued: F_body,x;
// mobile: −F_contact,x), summed in float64 block by block in a fixed order.
//
// Why a custom call: in XLA these are a dozen small loop fusions and four reductions per step,
// 0.23 ms of a 1.45 ms coupled step (15 004 grains, float32; benchmarks/RESULTS.md); here one
// pass over the grains, split over XLA's intra-op threads.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename T>
struct Grains {
  const T *vx_half, *vz_half, *omega_half, *fx, *fz, *torque, *overlap, *bx, *bz;
  const T *inv_mass, *inv_inertia, *z, *x_local, *radius, *margin;
  const bool* fixed;
  T *vx, *vz, *omega, *ax, *az, *alpha;
  T half, max_overlap, top;
  int32_t non_finite, too_deep, below_wall, fluid_top;
};

template <typename T>
struct Partial {  // one block's reductions
  int32_t raised = 0, first = -1;
  T pace2 = T(0), overlap = T(0);
  double bottom = 0.0;
};

// Error bits of one grain (step._error_codes). |x| ≤ the largest finite value is false for NaN
// and ±inf (std::isfinite does not vectorise); `fixed` is read as bytes, not bool (GCC does not
// vectorise the loop with bool loads: 92 against 6 µs for 15 004 grains).
template <typename T, bool CheckTop>
inline int32_t CodeOf(T z, T x_local, T vx, T vz, T overlap, uint8_t fixed, T radius,
                      const Grains<T>& g) {
  const T big = std::numeric_limits<T>::max();
  const bool finite = (std::fabs(z) <= big) & (std::fabs(x_local) <= big) &
                      (std::fabs(vx) <= big) & (std::fabs(vz) <= big);
  int32_t code = (finite ? 0 : g.non_finite) | (overlap > g.max_overlap ? g.too_deep : 0) |
                 ((z < T(0)) & (fixed == 0) ? g.below_wall : 0);
  if constexpr (CheckTop) code |= z + radius > g.top ? g.fluid_top : 0;
  return code;
}

// Grains [lo, hi) in one pass: the kick and the reductions (OpenMP SIMD reductions: vectorised
// without -ffast-math; the order of the float64 sum is fixed by the build).
template <typename T, bool CheckTop>
void Block(const Grains<T>& g, int64_t lo, int64_t hi, Partial<T>* out) {
  const T* __restrict__ vx_half = g.vx_half;
  const T* __restrict__ vz_half = g.vz_half;
  const T* __restrict__ omega_half = g.omega_half;
  const T* __restrict__ fx = g.fx;
  const T* __restrict__ fz = g.fz;
  const T* __restrict__ torque = g.torque;
  const T* __restrict__ overlap = g.overlap;
  const T* __restrict__ bx = g.bx;
  const T* __restrict__ bz = g.bz;
  const T* __restrict__ inv_mass = g.inv_mass;
  const T* __restrict__ inv_inertia = g.inv_inertia;
  const T* __restrict__ z = g.z;
  const T* __restrict__ x_local = g.x_local;
  const T* __restrict__ radius = g.radius;
  const T* __restrict__ margin = g.margin;
  const uint8_t* __restrict__ fixed = reinterpret_cast<const uint8_t*>(g.fixed);
  T* __restrict__ vx = g.vx;
  T* __restrict__ vz = g.vz;
  T* __restrict__ omega = g.omega;
  T* __restrict__ ax = g.ax;
  T* __restrict__ az = g.az;
  T* __restrict__ alpha = g.alpha;
  const T half = g.half;
  int32_t raised = 0;
  // maxima that skip a NaN (it raises NON_FINITE): the comparison is false for it, so the result
  // is the largest of the other values whatever the order of the lanes
  T pace2 = T(0), deepest = T(0);
  double bottom = 0.0;
#pragma omp simd reduction(|: raised) reduction(max: pace2, deepest) reduction(+: bottom)
  for (int64_t i = lo; i < hi; ++i) {
    const T a_x = (fx[i] + bx[i]) * inv_mass[i], a_z = (fz[i] + bz[i]) * inv_mass[i];
    const T a_rot = torque[i] * inv_inertia[i];
    const T v_x = vx_half[i] + half * a_x, v_z = vz_half[i] + half * a_z;
    ax[i] = a_x;
    az[i] = a_z;
    alpha[i] = a_rot;
    vx[i] = v_x;
    vz[i] = v_z;
    omega[i] = omega_half[i] + half * a_rot;
    raised |= CodeOf<T, CheckTop>(z[i], x_local[i], v_x, v_z, overlap[i], fixed[i], radius[i],
                                  g);
    const T s = (vx_half[i] * vx_half[i] + vz_half[i] * vz_half[i]) / (margin[i] * margin[i]);
    pace2 = s > pace2 ? s : pace2;
    deepest = overlap[i] > deepest ? overlap[i] : deepest;
    const T f = fixed[i] != 0 ? bx[i] : -fx[i];
    bottom += double(f);
  }
  Partial<T> r;
  r.raised = raised;
  r.pace2 = pace2;
  r.overlap = deepest;
  r.bottom = bottom;
  for (int64_t i = lo; raised != 0 && i < hi; ++i) {  // rare: the block's first culprit
    if (CodeOf<T, CheckTop>(z[i], x_local[i], vx[i], vz[i], overlap[i], fixed[i], radius[i],
                            g) != 0) {
      r.first = int32_t(i);
      break;
    }
  }
  *out = r;
}

constexpr int64_t kBlock = 4096;

template <typename T, ffi::DataType D>
ffi::Error StepEnd(ffi::ThreadPool pool, ffi::Buffer<D> vx_half, ffi::Buffer<D> vz_half,
                   ffi::Buffer<D> omega_half, ffi::Buffer<D> fx, ffi::Buffer<D> fz,
                   ffi::Buffer<D> torque, ffi::Buffer<D> overlap, ffi::Buffer<D> bx,
                   ffi::Buffer<D> bz, ffi::Buffer<D> inv_mass, ffi::Buffer<D> inv_inertia,
                   ffi::Buffer<D> z, ffi::Buffer<D> x_local, ffi::Buffer<D> radius,
                   ffi::Buffer<ffi::PRED> fixed, ffi::Buffer<D> margin,
                   ffi::Buffer<D> scalars,
                   ffi::ResultBuffer<D> vx, ffi::ResultBuffer<D> vz, ffi::ResultBuffer<D> omega,
                   ffi::ResultBuffer<D> ax, ffi::ResultBuffer<D> az, ffi::ResultBuffer<D> alpha,
                   ffi::ResultBuffer<ffi::S32> raised, ffi::ResultBuffer<ffi::S32> culprit,
                   ffi::ResultBuffer<D> pace2, ffi::ResultBuffer<D> max_overlap,
                   ffi::ResultBuffer<ffi::F64> bottom, int64_t non_finite, int64_t too_deep,
                   int64_t below_wall, int64_t fluid_top, bool check_top) {
  const int64_t n = z.element_count();
  for (const auto* b : {&vx_half, &vz_half, &omega_half, &fx, &fz, &torque, &overlap, &bx, &bz,
                        &inv_mass, &inv_inertia, &x_local, &radius, &margin}) {
    if (b->element_count() != n) {
      return ffi::Error::InvalidArgument("jaxsed_step_end: inconsistent shapes");
    }
  }
  if (fixed.element_count() != n || scalars.element_count() != 3) {
    return ffi::Error::InvalidArgument("jaxsed_step_end: inconsistent shapes");
  }
  Grains<T> g;
  g.vx_half = vx_half.typed_data(); g.vz_half = vz_half.typed_data();
  g.omega_half = omega_half.typed_data(); g.fx = fx.typed_data(); g.fz = fz.typed_data();
  g.torque = torque.typed_data(); g.overlap = overlap.typed_data(); g.bx = bx.typed_data();
  g.bz = bz.typed_data(); g.inv_mass = inv_mass.typed_data();
  g.inv_inertia = inv_inertia.typed_data(); g.z = z.typed_data();
  g.x_local = x_local.typed_data(); g.radius = radius.typed_data(); g.fixed = fixed.typed_data();
  g.margin = margin.typed_data();
  g.vx = vx->typed_data(); g.vz = vz->typed_data(); g.omega = omega->typed_data();
  g.ax = ax->typed_data(); g.az = az->typed_data(); g.alpha = alpha->typed_data();
  const T* s = scalars.typed_data();
  g.half = s[0]; g.max_overlap = s[1]; g.top = s[2];
  g.non_finite = int32_t(non_finite); g.too_deep = int32_t(too_deep);
  g.below_wall = int32_t(below_wall); g.fluid_top = int32_t(fluid_top);

  const int64_t blocks = (n + kBlock - 1) / kBlock;
  std::vector<Partial<T>> parts(std::max<int64_t>(blocks, 1));
  Partial<T>* p = parts.data();
  const auto block = check_top ? Block<T, true> : Block<T, false>;
  jaxsed::ParallelBlocks(pool, n, kBlock, [g, p, block](int64_t lo, int64_t hi) {
    block(g, lo, hi, p + lo / kBlock);
    return int64_t(0);
  });
  Partial<T> all;  // the blocks in order: the first culprit, a fixed order of the float64 sum
  for (int64_t b = 0; b < blocks; ++b) {
    all.raised |= p[b].raised;
    if (all.first < 0) all.first = p[b].first;
    all.pace2 = all.pace2 > p[b].pace2 ? all.pace2 : p[b].pace2;
    all.overlap = all.overlap > p[b].overlap ? all.overlap : p[b].overlap;
    all.bottom += p[b].bottom;
  }
  *raised->typed_data() = all.raised;
  *culprit->typed_data() = all.first < 0 ? 0 : all.first;
  *pace2->typed_data() = all.pace2;
  *max_overlap->typed_data() = all.overlap;
  *bottom->typed_data() = all.bottom;
  return ffi::Error::Success();
}

}  // namespace

#define JAXSED_BIND_STEP_END(D)                                                               \
  ffi::Ffi::Bind()                                                                           \
      .Ctx<ffi::ThreadPool>()                                                                \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<ffi::PRED>>()             \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                                           \
      .Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>()                     \
      .Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>()                     \
      .Ret<ffi::Buffer<ffi::S32>>().Ret<ffi::Buffer<ffi::S32>>()                             \
      .Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<ffi::F64>>()              \
      .Attr<int64_t>("non_finite").Attr<int64_t>("too_deep").Attr<int64_t>("below_wall")     \
      .Attr<int64_t>("fluid_top").Attr<bool>("check_top")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedStepEndF32, (StepEnd<float, ffi::F32>),
                              JAXSED_BIND_STEP_END(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedStepEndF64, (StepEnd<double, ffi::F64>),
                              JAXSED_BIND_STEP_END(ffi::F64));
