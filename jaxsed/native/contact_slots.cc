// The slot loop of jaxsed.contacts.contact_forces as an XLA FFI custom call for the CPU.
//
// Same law, same order of operations as the XLA formulation (MODEL.md Sec. 3; the Python
// docstring of jaxsed/contacts.py gives the equations): for each slot k of each grain i with
// partner j = nbr[k, i], the branch vector, overlap δ = reach − |r_ij|, the normal and
// Coulomb-capped tangential forces and the updated spring ξ; then the grain's contact with the
// bottom wall (contacts._wall). Returns the contact force and torque of each grain, its largest
// overlap, the new springs [K, N] and [N] of the wall, and the number of contacts (touching
// pairs, each once, plus wall contacts): contacts._contact_forces_xla's ContactResult.
//
// Why a custom call: XLA's CPU backend evaluates the slot arithmetic once per consumer (five
// loop fusions) with scalar gathers; this loop computes each slot once (with the spring laws
// only the slots that touch), keeps each row's sums in registers and splits its rows over XLA's
// intra-op thread pool (benchmarks/RESULTS.md, "Native kernels"). Built on first use by
// jaxsed/native.py; the XLA formulation stays the reference and supplies the derivatives.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename T>
struct Slots {
  int64_t n, capacity, partners;
  int32_t n_cells;
  T k_n, zeta_or_gamma, k_t, mu_c, gamma_t_ratio, dt, cell_width, sqrt_k;
  const int32_t *cell, *q_cell, *nbr;
  const T *x_local, *z, *vx, *vz, *spin;
  const T *q_x_local, *q_z, *q_vx, *q_vz, *q_spin;
  const T *reach, *sqrt_m_red, *xi;
  const T *radius, *sqrt_k_m_wall, *xi_wall;
  const bool* fixed;
  T *fx, *fz, *torque, *overlap, *xi_out, *xi_wall_out;
};

// The normal and capped tangential force of one contact and its updated spring
// (contacts._pair_law); `gamma` is the normal damping coefficient.
template <typename T, bool Clamp, bool Spring>
inline void PairLaw(T k_n, T k_t, T mu_c, T gtr, T dt, T delta, T delta_dot, T v_t, T gamma,
                    bool touching, T* f_n_out, T* f_t_out, T* xi) {
  // a dashpot switched on between two steps acts over the part of the kicks' span after the
  // contact's onset (contacts._pair_law)
  if (delta > T(0) && delta < delta_dot * dt) gamma *= T(0.5) + delta / (delta_dot * dt);
  T f_n = k_n * delta + gamma * delta_dot;
  if constexpr (Clamp) f_n = f_n > T(0) ? f_n : T(0);
  f_n = touching ? f_n : T(0);
  const T cap = mu_c * f_n;
  const T damping_t = gtr * gamma * v_t;
  T f_t;
  if constexpr (Spring) {
    T x = *xi + v_t * dt;
    const T trial = k_t * x + damping_t;
    f_t = trial > -cap ? trial : -cap;
    f_t = f_t < cap ? f_t : cap;
    // on slip the spring shrinks so that spring + dashpot equal the Coulomb force
    *xi = touching ? (trial == f_t ? x : (f_t - damping_t) / k_t) : T(0);
  } else {
    f_t = damping_t > -cap ? damping_t : -cap;
    f_t = f_t < cap ? f_t : cap;
  }
  *f_n_out = f_n;
  *f_t_out = f_t;
}

constexpr int64_t kTile = 64;  // rows that skip their trailing empty slots together

// Rows [lo, hi) (at most kTile), then their wall contacts; returns the number of touching
// slots plus 2^32 × the number of wall contacts. Each row runs through its slots with its sums
// in registers (slots outer with the sums in memory was no faster: benchmarks/RESULTS.md,
// "Native kernels"). The rows' loop is `omp simd`, which GCC 12 vectorises for the
// viscous-friction laws only (the spring laws stay scalar: vectorised with -fno-trapping-math
// they ran slower). The slots after the last one filled for some row of the tile are skipped
// (their springs set as the law would: 0, or unchanged for viscous friction): the table is
// filled from slot 0, so most tiles end in empty slots. The spring laws, scalar, also skip
// each empty slot and each slot whose grains do not touch: the slot's +0 forces leave the
// sums, which start at +0 and never become −0, as they were, bit for bit, and its spring is 0.
// Most slots of a bed are empty or do not touch, and skipping them is what the scalar loop
// buys (benchmarks/RESULTS.md, "Native kernels"). A row's slots are summed in slot order, as
// XLA does.
template <typename T, bool Rotation, bool Clamp, bool Spring, bool GammaConst>
int64_t Tile(const Slots<T>& a, int64_t lo, int64_t hi) {
  const int64_t n = a.n;
  const int32_t nc = a.n_cells, half = a.n_cells / 2, last = int32_t(a.partners - 1);
  const int32_t* __restrict__ ci = a.cell;
  const int32_t* __restrict__ cj = a.q_cell;
  const T* __restrict__ xli = a.x_local;
  const T* __restrict__ zi = a.z;
  const T* __restrict__ vxi = a.vx;
  const T* __restrict__ vzi = a.vz;
  const T* __restrict__ spi = a.spin;
  const T* __restrict__ xlj = a.q_x_local;
  const T* __restrict__ zj = a.q_z;
  const T* __restrict__ vxj = a.q_vx;
  const T* __restrict__ vzj = a.q_vz;
  const T* __restrict__ spj = a.q_spin;
  T* __restrict__ fx = a.fx;
  T* __restrict__ fz = a.fz;
  T* __restrict__ ft = a.torque;  // Σ f_t over the slots, then R_i times it plus the wall's
  T* __restrict__ ov = a.overlap;
  const T k_n = a.k_n, zg = a.zeta_or_gamma, k_t = a.k_t, mu_c = a.mu_c;
  const T gtr = a.gamma_t_ratio, dt = a.dt, cw = a.cell_width, sqrt_k = a.sqrt_k;
  // the slots up to the last one filled for some row of the tile
  int64_t used = a.capacity;
  for (; used > 0; --used) {
    const int32_t* __restrict__ nb = a.nbr + (used - 1) * n;
    bool filled = false;
    for (int64_t i = lo; i < hi; ++i) filled |= nb[i] <= last;
    if (filled) break;
  }
  for (int64_t k = used; k < a.capacity; ++k) {  // the others: springs as the law leaves them
    const T* xk = a.xi + k * n;
    T* xo = a.xi_out + k * n;
    for (int64_t i = lo; i < hi; ++i) xo[i] = Spring ? T(0) : xk[i];
  }
  const int32_t* __restrict__ nbr = a.nbr;
  const T* __restrict__ reach = a.reach;
  const T* __restrict__ smr = a.sqrt_m_red;
  const T* xin = a.xi;  // xi_out may alias xi (in place): same element read, then written
  T* xout = a.xi_out;
  int32_t count = 0;
#pragma omp simd reduction(+: count)
  for (int64_t i = lo; i < hi; ++i) {
    T fxa = T(0), fza = T(0), fta = T(0), ova = T(0);
    for (int64_t k = 0; k < used; ++k) {
      const int64_t at = k * n + i;
      if constexpr (Spring) {  // the scalar loop skips an empty slot (see above)
        if (nbr[at] > last) { xout[at] = T(0); continue; }
      }
      const int32_t j = nbr[at] < last ? nbr[at] : last;  // an empty slot (index N) has reach 0
      int32_t dc = cj[j] - ci[i];                     // minimum image of the column offset
      dc = dc >= nc - half ? dc - nc : dc;
      dc = dc < -half ? dc + nc : dc;
      const T dx = T(dc) * cw + (xlj[j] - xli[i]);
      const T dz = zj[j] - zi[i];
      const T d2 = dx * dx + dz * dz;
      if constexpr (Spring) {  // and a slot whose grains do not touch, decided before the root
        const T r = reach[at];  // (a margin of 1e-3 keeps every slot with reach − |r_ij| > 0)
        if (!(d2 < r * r * T(1.001))) { xout[at] = T(0); continue; }
      }
      const T dist = std::sqrt(d2);
      const T delta = reach[at] - dist;
      const bool touching = delta > T(0);
      // 1/dist for every slot, as XLA's 1/(touching ? dist : 1) for the touching ones: a slot
      // that does not touch gets f_n = f_t = +0 and the spring of an open contact whatever its
      // n (the same signs of n, so the same signed zeros); the select was a branch around the
      // division, mispredicted along the row (a slower contact call: benchmarks/RESULTS.md).
      // The floor keeps n finite for an empty slot whose clamped partner is the grain itself;
      // only grains at one point, which XLA gives a NaN, differ.
      const T inv_dist = T(1) / std::max(dist, std::numeric_limits<T>::min());
      const T nx = dx * inv_dist, nz = dz * inv_dist;
      const T dvx = vxj[j] - vxi[i], dvz = vzj[j] - vzi[i];
      T v_t = dvx * nz - dvz * nx;
      if constexpr (Rotation) v_t = v_t - (spi[i] + spj[j]);
      const T delta_dot = -(dvx * nx + dvz * nz);
      const T gamma = GammaConst ? zg : T(2) * zg * (sqrt_k * smr[at]);
      T f_n, f_t, x = xin[at];
      PairLaw<T, Clamp, Spring>(k_n, k_t, mu_c, gtr, dt, delta, delta_dot, v_t, gamma, touching,
                                &f_n, &f_t, &x);
      xout[at] = x;
      fxa = fxa - f_n * nx + f_t * nz;
      fza = fza - f_n * nz - f_t * nx;
      fta = fta + f_t;
      const T o = touching ? delta : T(0);
      ova = ova > o ? ova : o;
      count += touching ? 1 : 0;
    }
    fx[i] = fxa;
    fz[i] = fza;
    ft[i] = fta;
    ov[i] = ova;
  }
  int64_t touching_slots = count;
  // the bottom wall: partner at rest below, n = (0, −1), t = (−1, 0) (contacts._wall)
  const T* __restrict__ radius = a.radius;
  const T* __restrict__ skw = a.sqrt_k_m_wall;
  const T* __restrict__ xw = a.xi_wall;
  // `fixed` read as bytes and the count in 32 bits: with bool loads, `&&` or a 64-bit count
  // GCC leaves this loop scalar
  const uint8_t* __restrict__ fixed = reinterpret_cast<const uint8_t*>(a.fixed);
  T* __restrict__ xwo = a.xi_wall_out;
  int32_t wall_contacts = 0;
#pragma omp simd reduction(+: wall_contacts)
  for (int64_t i = lo; i < hi; ++i) {
    const T r = radius[i];
    const T delta = r - zi[i];
    const bool touching = (fixed[i] == 0) & (delta > T(0));
    T v_t = vxi[i];
    if constexpr (Rotation) v_t = v_t - spi[i];
    const T gamma = GammaConst ? zg : T(2) * zg * skw[i];
    T f_n, f_t, x = xw[i];
    PairLaw<T, Clamp, Spring>(k_n, k_t, mu_c, gtr, dt, delta, -vzi[i], v_t, gamma, touching,
                              &f_n, &f_t, &x);
    xwo[i] = x;
    fx[i] = fx[i] - f_t;
    fz[i] = fz[i] + f_n;
    ft[i] = r * ft[i] + r * f_t;
    const T o = touching ? delta : T(0);
    ov[i] = ov[i] > o ? ov[i] : o;
    wall_contacts += touching ? 1 : 0;
  }
  return touching_slots + (int64_t(wall_contacts) << 32);
}

template <typename T, bool Rotation, bool Clamp, bool Spring, bool GammaConst>
int64_t Rows(const Slots<T>& a, int64_t lo, int64_t hi) {
  int64_t touching_slots = 0;
  for (int64_t tile = lo; tile < hi; tile += kTile) {
    touching_slots += Tile<T, Rotation, Clamp, Spring, GammaConst>(a, tile, std::min(hi, tile + kTile));
  }
  return touching_slots;
}

template <typename T>
using RowsFn = int64_t (*)(const Slots<T>&, int64_t, int64_t);

template <typename T, bool R, bool C, bool S>
RowsFn<T> Pick3(bool g) { return g ? Rows<T, R, C, S, true> : Rows<T, R, C, S, false>; }
template <typename T, bool R, bool C>
RowsFn<T> Pick2(bool s, bool g) { return s ? Pick3<T, R, C, true>(g) : Pick3<T, R, C, false>(g); }
template <typename T, bool R>
RowsFn<T> Pick1(bool c, bool s, bool g) { return c ? Pick2<T, R, true>(s, g) : Pick2<T, R, false>(s, g); }

constexpr int64_t kBlock = 2048;  // rows per block: 8 blocks for 15 000 grains

template <typename T, ffi::DataType D>
ffi::Error SlotSums(ffi::ThreadPool pool,
                    ffi::Buffer<ffi::S32> cell, ffi::Buffer<D> x_local, ffi::Buffer<D> z,
                    ffi::Buffer<D> vx, ffi::Buffer<D> vz, ffi::Buffer<D> spin,
                    ffi::Buffer<ffi::S32> q_cell, ffi::Buffer<D> q_x_local, ffi::Buffer<D> q_z,
                    ffi::Buffer<D> q_vx, ffi::Buffer<D> q_vz, ffi::Buffer<D> q_spin,
                    ffi::Buffer<ffi::S32> nbr, ffi::Buffer<D> reach, ffi::Buffer<D> sqrt_m_red,
                    ffi::Buffer<D> xi, ffi::Buffer<D> scalars, ffi::Buffer<D> radius,
                    ffi::Buffer<ffi::PRED> fixed, ffi::Buffer<D> sqrt_k_m_wall,
                    ffi::Buffer<D> xi_wall,
                    ffi::ResultBuffer<D> fx, ffi::ResultBuffer<D> fz, ffi::ResultBuffer<D> torque,
                    ffi::ResultBuffer<D> overlap, ffi::ResultBuffer<D> xi_out,
                    ffi::ResultBuffer<D> xi_wall_out, ffi::ResultBuffer<ffi::S32> n_contacts,
                    int64_t n_cells, bool rotation, bool clamp, bool spring, bool gamma_const) {
  Slots<T> a;
  a.n = z.element_count();
  a.capacity = a.n ? nbr.element_count() / a.n : 0;
  a.partners = q_z.element_count();
  if (scalars.element_count() != 8 || a.capacity * a.n != nbr.element_count() ||
      xi.element_count() != nbr.element_count() || radius.element_count() != a.n ||
      fixed.element_count() != a.n || sqrt_k_m_wall.element_count() != a.n ||
      xi_wall.element_count() != a.n) {
    return ffi::Error::InvalidArgument("jaxsed_contact_slots: inconsistent shapes");
  }
  a.n_cells = int32_t(n_cells);
  const T* s = scalars.typed_data();
  a.k_n = s[0]; a.zeta_or_gamma = s[1]; a.k_t = s[2]; a.mu_c = s[3];
  a.gamma_t_ratio = s[4]; a.dt = s[5]; a.cell_width = s[6]; a.sqrt_k = s[7];
  a.cell = cell.typed_data(); a.q_cell = q_cell.typed_data(); a.nbr = nbr.typed_data();
  a.x_local = x_local.typed_data(); a.z = z.typed_data(); a.vx = vx.typed_data();
  a.vz = vz.typed_data(); a.spin = spin.typed_data();
  a.q_x_local = q_x_local.typed_data(); a.q_z = q_z.typed_data(); a.q_vx = q_vx.typed_data();
  a.q_vz = q_vz.typed_data(); a.q_spin = q_spin.typed_data();
  a.reach = reach.typed_data(); a.sqrt_m_red = sqrt_m_red.typed_data(); a.xi = xi.typed_data();
  a.radius = radius.typed_data(); a.fixed = fixed.typed_data();
  a.sqrt_k_m_wall = sqrt_k_m_wall.typed_data(); a.xi_wall = xi_wall.typed_data();
  a.fx = fx->typed_data(); a.fz = fz->typed_data(); a.torque = torque->typed_data();
  a.overlap = overlap->typed_data(); a.xi_out = xi_out->typed_data();
  a.xi_wall_out = xi_wall_out->typed_data();
  const RowsFn<T> rows = rotation ? Pick1<T, true>(clamp, spring, gamma_const)
                                  : Pick1<T, false>(clamp, spring, gamma_const);

  const int64_t counts = jaxsed::ParallelBlocks(
      pool, a.n, kBlock, [a, rows](int64_t lo, int64_t hi) { return rows(a, lo, hi); });
  const int64_t slots = counts & 0xffffffff, wall = counts >> 32;
  *n_contacts->typed_data() = int32_t(slots / 2 + wall);
  return ffi::Error::Success();
}

}  // namespace

#define JAXSED_BIND_SLOTS(D)                                                                  \
  ffi::Ffi::Bind()                                                                           \
      .Ctx<ffi::ThreadPool>()                                                                \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()              \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()              \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()              \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                                           \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<ffi::PRED>>().Arg<ffi::Buffer<D>>()             \
      .Arg<ffi::Buffer<D>>()                                                                 \
      .Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>()                     \
      .Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>().Ret<ffi::Buffer<D>>()                     \
      .Ret<ffi::Buffer<ffi::S32>>()                                                          \
      .Attr<int64_t>("n_cells").Attr<bool>("rotation").Attr<bool>("clamp")                   \
      .Attr<bool>("spring").Attr<bool>("gamma_const")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedContactSlotsF32, (SlotSums<float, ffi::F32>),
                              JAXSED_BIND_SLOTS(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedContactSlotsF64, (SlotSums<double, ffi::F64>),
                              JAXSED_BIND_SLOTS(ffi::F64));
