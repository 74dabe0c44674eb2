// The contact part of a profile sample (jaxsed.diagnostics.accumulate) as an XLA FFI custom call
// for the CPU: from the per-slot forces and branch vectors, the eight contact-stress and
// energy-flux rows spread over each contact's segment (the box kernel of MODEL.md 7.2) and the
// four collisional-dissipation rows at the owner's bin, the bottom wall included.
//
// Same rows and segment construction as the XLA formulation (diagnostics.accumulate and
// _segment_sums_xla): a segment [lo, hi] with weights w adds ρ = w/(hi − lo) times the part of
// [0, hi] inside each bin and removes that of [0, lo], as (ρ (y − face), ρ) at the cell of y,
// and one pass down the bins turns the densities above each bin into widths; a segment shorter
// than 1e-9 counts w at its point. Why a custom call: XLA's CPU fusion evaluates the pair law
// again inside the fusion of each of the twelve rows, and scatters each row as a scalar loop
// (benchmarks/RESULTS.md, "Profile sampling"); here the slots are read once, in float64, split
// into blocks of grains over XLA's threads, each block into its own sums (added at the end).
#include <algorithm>
#include <cstdint>
#include <vector>

#include "fluid_grid.h"
#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kRows = 8;       // contact-stress and flux rows (diagnostics.accumulate's `pair`)
constexpr int kCollision = 4;  // collisional rows
constexpr int64_t kStride = 2 * kRows + kCollision;  // per bin: parts, densities, collisions
constexpr int64_t kMinBlock = 2048;  // grains per block at least; at most 2 blocks per thread

struct Bins {
  const int32_t* table;
  const double *upper, *faces;
  double inv_dz, top;
  int32_t table_last, last_cell;
  bool stretched;

  int32_t CellOf(double y) const {
    return jaxsed::CellOf<double>(y, inv_dz, table, table_last, upper, last_cell, stretched);
  }
};

// Adds one segment's eight weights (w) into `sums`.
inline void Segment(const Bins& b, double lo, double hi, const double* w, double* sums) {
  const double length = hi - lo;
  const int32_t low = b.CellOf(lo);
  double* at_low = sums + low * kStride;
  if (length < 1e-9) {
    for (int r = 0; r < kRows; ++r) at_low[r] += w[r];
    return;
  }
  const int32_t high = b.CellOf(hi);
  double* at_high = sums + high * kStride;
  const double into_high = hi - b.faces[high], into_low = lo - b.faces[low];
  for (int r = 0; r < kRows; ++r) {
    const double density = w[r] / length;
    at_high[r] += density * into_high;
    at_high[kRows + r] += density;
    at_low[r] -= density * into_low;
    at_low[kRows + r] -= density;
  }
}

template <typename T>
struct Sample {
  int64_t n, capacity;
  const double *z, *vx, *vz;  // float64 (the sums' precision)
  const int32_t* partner;     // [K, N]
  const T *fx, *fz, *dx, *dz, *wall_fx, *wall_fz;
};

// Grains [lo, hi): their slots' segments and collisions, their wall contact.
template <typename T>
void Grains(const Bins& b, const Sample<T>& s, int64_t lo, int64_t hi, double* sums) {
  for (int64_t m = lo; m < hi; ++m) {
    const double zm = s.z[m];
    if (!(zm >= 0.0 && zm < b.top)) continue;  // outside the bins: counted as escaped
    const double vxm = s.vx[m], vzm = s.vz[m];
    double coll[kCollision] = {0.0, 0.0, 0.0, 0.0};
    for (int64_t k = 0; k < s.capacity; ++k) {
      const int64_t slot = k * s.n + m;
      const int32_t j = s.partner[slot];
      if (j >= s.n) continue;  // an empty slot
      const double zj = s.z[j];
      if (!(zj >= 0.0 && zj < b.top)) continue;
      const double fx = double(s.fx[slot]), fz = double(s.fz[slot]);
      const double rx = -double(s.dx[slot]), rz = -double(s.dz[slot]);
      const double vbx = 0.5 * (vxm + s.vx[j]), vbz = 0.5 * (vzm + s.vz[j]);
      const double w[kRows] = {fx * rx,       fz * rz,       fx * rz,       fz * rx,
                               fx * vbx * rz, fx * vbz * rz, fz * vbx * rz, fz * vbz * rz};
      const double other = zm - rz;
      Segment(b, std::min(zm, other), std::max(zm, other), w, sums);
      const double dvx = vxm - s.vx[j], dvz = vzm - s.vz[j];
      coll[0] += fx * dvx;
      coll[1] += fx * dvz;
      coll[2] += fz * dvx;
      coll[3] += fz * dvz;
    }
    // the wall as partner at (x_m, 0): r = (0, z_m), v = 0, counted once (both orderings)
    const double wx = 2.0 * double(s.wall_fx[m]), wz = 2.0 * double(s.wall_fz[m]);
    const double w[kRows] = {0.0,
                             wz * zm,
                             wx * zm,
                             0.0,
                             wx * 0.5 * vxm * zm,
                             wx * 0.5 * vzm * zm,
                             wz * 0.5 * vxm * zm,
                             wz * 0.5 * vzm * zm};
    Segment(b, 0.0, zm, w, sums);
    double* at = sums + b.CellOf(zm) * kStride + 2 * kRows;
    at[0] += coll[0] + 0.5 * wx * vxm;
    at[1] += coll[1] + 0.5 * wx * vzm;
    at[2] += coll[2] + 0.5 * wz * vxm;
    at[3] += coll[3] + 0.5 * wz * vzm;
  }
}

template <typename T, ffi::DataType D>
ffi::Error ContactSample(ffi::ThreadPool pool, ffi::Buffer<ffi::F64> z, ffi::Buffer<ffi::F64> vx,
                         ffi::Buffer<ffi::F64> vz, ffi::Buffer<ffi::S32> partner,
                         ffi::Buffer<D> fx, ffi::Buffer<D> fz, ffi::Buffer<D> dx,
                         ffi::Buffer<D> dz, ffi::Buffer<D> wall_fx, ffi::Buffer<D> wall_fz,
                         ffi::Buffer<ffi::S32> table, ffi::Buffer<ffi::F64> upper,
                         ffi::Buffer<ffi::F64> faces, ffi::ResultBuffer<ffi::F64> contact,
                         ffi::ResultBuffer<ffi::F64> collision, double dz_bins,
                         bool stretched) {
  const int64_t n = z.element_count(), cells = faces.element_count() - 1;
  const int64_t capacity = n > 0 ? partner.element_count() / n : 0;
  const int64_t slots = capacity * n;
  if (cells < 1 || vx.element_count() != n || vz.element_count() != n ||
      partner.element_count() != slots || fx.element_count() != slots ||
      fz.element_count() != slots || dx.element_count() != slots ||
      dz.element_count() != slots || wall_fx.element_count() != n ||
      wall_fz.element_count() != n || upper.element_count() != cells ||
      table.element_count() < 1 || contact->element_count() != kRows * cells ||
      collision->element_count() != kCollision * cells) {
    return ffi::Error::InvalidArgument("jaxsed_contact_sample: inconsistent shapes");
  }
  const Bins b{table.typed_data(), upper.typed_data(), faces.typed_data(), 1.0 / dz_bins,
               faces.typed_data()[cells], int32_t(table.element_count() - 1),
               int32_t(cells - 1), stretched};
  const Sample<T> s{n, capacity, z.typed_data(), vx.typed_data(), vz.typed_data(),
                    partner.typed_data(), fx.typed_data(), fz.typed_data(), dx.typed_data(),
                    dz.typed_data(), wall_fx.typed_data(), wall_fz.typed_data()};
  const int64_t row = cells * kStride;
  const int64_t most = std::max<int64_t>(1, 2 * pool.num_threads());
  const int64_t blocks = std::max<int64_t>(1, std::min((n + kMinBlock - 1) / kMinBlock, most));
  const int64_t block = std::max<int64_t>(1, (n + blocks - 1) / blocks);
  std::vector<double> sums(blocks * row, 0.0);
  double* base = sums.data();
  auto grains = [&b, &s, base, block, row](int64_t lo, int64_t hi) {
    Grains<T>(b, s, lo, hi, base + (lo / block) * row);
    return int64_t(0);
  };
  if (n > 0) jaxsed::ParallelBlocks(pool, n, block, grains);
  for (int64_t k = 1; k < blocks; ++k) {
    for (int64_t j = 0; j < row; ++j) base[j] += base[k * row + j];
  }
  double* out = contact->typed_data();
  double* coll = collision->typed_data();
  const double* f = b.faces;
  for (int r = 0; r < kRows; ++r) {
    double above = 0.0;  // Σ of the densities of segments that end in a bin above this one
    for (int64_t k = cells - 1; k >= 0; --k) {
      const double* bin = base + k * kStride;
      out[r * cells + k] = bin[r] + (f[k + 1] - f[k]) * above;
      above += bin[kRows + r];
    }
  }
  for (int c = 0; c < kCollision; ++c) {
    for (int64_t k = 0; k < cells; ++k) coll[c * cells + k] = base[k * kStride + 2 * kRows + c];
  }
  return ffi::Error::Success();
}

}  // namespace

#define JAXSED_BIND_CONTACT_SAMPLE(D)                                                         \
  ffi::Ffi::Bind()                                                                           \
      .Ctx<ffi::ThreadPool>()                                                                \
      .Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>() \
      .Arg<ffi::Buffer<ffi::S32>>()                                                          \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>() \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                                           \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::F64>>().Arg<ffi::Buffer<ffi::F64>>() \
      .Ret<ffi::Buffer<ffi::F64>>().Ret<ffi::Buffer<ffi::F64>>()                             \
      .Attr<double>("dz").Attr<bool>("stretched")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedContactSampleF32, (ContactSample<float, ffi::F32>),
                              JAXSED_BIND_CONTACT_SAMPLE(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedContactSampleF64, (ContactSample<double, ffi::F64>),
                              JAXSED_BIND_CONTACT_SAMPLE(ffi::F64));
