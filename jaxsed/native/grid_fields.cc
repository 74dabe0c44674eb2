// Particle → fluid-cell fields by exact sphere–slab overlap as XLA FFI custom calls for the CPU:
// jaxsed.fields.grid_fields (given weights) and jaxsed.coupling's drag fields (φ, β and the
// drag density of the fluid update, weights computed here from the frozen fluid).
//
// Same construction and precision as the XLA formulation (MODEL.md 5.1; the Python docstring of
// jaxsed/fields.py gives the equations): the share of sphere n below height y is a cubic in y
// between its bottom and top, so Σ_n w_n C_n(f)/V_n at every face f is a cumulative sum of the
// cubics' coefficients, added at the first face above the sphere's bottom and removed (with w_n
// added) at the first face above its top; in float64 whatever the run's precision. XLA runs the
// 2 × 4 × F scatters per grain as scalar loops with [F·4, N] transposes around them (≈ 2 ms of a
// 15 000-grain fluid update); here they are one pass over the grains, split into blocks over
// XLA's threads, each block scattering into its own face sums (added at the end).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "fluid_grid.h"
#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename T>
struct Geometry {
  const T *z, *size, *upper;
  const int32_t* table;
  const double* faces;
  int64_t n, n_faces;
  T size_to_radius;  // 1 (radii given) or 1/2 (diameters): exact in either precision
  T inv_dz, top;
  int32_t table_last, last_cell;
  bool stretched;

  T Radius(int64_t i) const { return size_to_radius * size[i]; }

  // first face above y: 0 below the wall, n_faces (dropped) at or above the top face
  int64_t FirstFaceAbove(T y) const {
    if (y < T(0)) return 0;
    if (y >= top) return n_faces;
    return jaxsed::CellOf<T>(y, inv_dz, table, table_last, upper, last_cell, stretched) + 1;
  }
};

constexpr int64_t kChunk = 256;  // grains whose weights are computed together (vectorised)

// Face sums of grains [lo, hi): per face, contiguous, the F·4 cubic coefficients (field-major),
// then the F whole weights. `weights(lo, hi, w)` writes the F weights of grains [lo, hi)
// (hi − lo ≤ kChunk) into w[field · kChunk + i − lo].
template <typename T, int F, typename Weights>
void Scatter(const Geometry<T>& g, int64_t lo, int64_t hi, const Weights& weights,
             double* __restrict__ sums) {
  constexpr int64_t stride = F * 5;
  double w[F * kChunk];
  for (int64_t start = lo; start < hi; start += kChunk) {
    const int64_t stop = std::min(hi, start + kChunk);
    weights(start, stop, w);
    for (int64_t i = start; i < stop; ++i) {
      const T radius = g.Radius(i);
      const double zz = double(g.z[i]), r = double(radius);
      const double scale = 3.0 / (4.0 * (r * r * r));
      const double coefficient[4] = {
          scale * (zz * zz * zz / 3.0 - r * r * zz + 2.0 * (r * r * r) / 3.0),
          scale * (r * r - zz * zz), scale * zz, scale * (-1.0 / 3.0)};
      const int64_t below = g.FirstFaceAbove(g.z[i] - radius);
      const int64_t above = g.FirstFaceAbove(g.z[i] + radius);
      const double* wi = w + (i - start);
      if (below < g.n_faces) {
        double* row = sums + below * stride;
        for (int field = 0; field < F; ++field) {
          for (int power = 0; power < 4; ++power) {
            row[field * 4 + power] += wi[field * kChunk] * coefficient[power];
          }
        }
      }
      if (above < g.n_faces) {
        double* row = sums + above * stride;
        for (int field = 0; field < F; ++field) {
          for (int power = 0; power < 4; ++power) {
            row[field * 4 + power] -= wi[field * kChunk] * coefficient[power];
          }
          row[F * 4 + field] += wi[field * kChunk];
        }
      }
    }
  }
}

constexpr int64_t kMinBlock = 2048;  // grains per block at least; at most 2 blocks per thread

// Scatters all grains block by block over the pool, adds the blocks' face sums, takes the
// cumulative sums over the faces and writes the [F, cells] fields.
template <typename T, int F, typename Weights>
void Fields(ffi::ThreadPool& pool, const Geometry<T>& g, const Weights& weights, double length,
            T* out) {
  constexpr int64_t stride = F * 5;
  const int64_t cells = g.n_faces - 1, row = g.n_faces * stride;
  const int64_t most = std::max<int64_t>(1, 2 * pool.num_threads());
  const int64_t blocks = std::max<int64_t>(1, std::min((g.n + kMinBlock - 1) / kMinBlock, most));
  const int64_t block = std::max<int64_t>(1, (g.n + blocks - 1) / blocks);
  std::vector<double> sums(blocks * row, 0.0);
  double* base = sums.data();
  auto scatter = [&g, &weights, base, block, row](int64_t lo, int64_t hi) {
    Scatter<T, F>(g, lo, hi, weights, base + (lo / block) * row);
    return int64_t(0);
  };
  jaxsed::ParallelBlocks(pool, g.n, block, scatter);
  for (int64_t b = 1; b < blocks; ++b) {
    for (int64_t j = 0; j < row; ++j) base[j] += base[b * row + j];
  }
  for (int64_t face = 1; face < g.n_faces; ++face) {  // cumulative sums over the faces
    for (int64_t j = 0; j < stride; ++j) base[face * stride + j] += base[(face - 1) * stride + j];
  }
  const double* f = g.faces;
  auto share = [&](int64_t field, int64_t face) {
    const double* r = base + face * stride;
    const double* c = r + field * 4;
    const double y = f[face];
    return ((c[0] + c[1] * y) + c[2] * (y * y)) + c[3] * (y * y * y) + r[F * 4 + field];
  };
  for (int64_t field = 0; field < F; ++field) {
    for (int64_t k = 0; k < cells; ++k) {
      const double width = f[k + 1] - f[k];
      out[field * cells + k] = T((share(field, k + 1) - share(field, k)) / (length * width));
    }
  }
}

template <typename T, ffi::DataType D>
bool MakeGeometry(ffi::Buffer<D>& z, ffi::Buffer<D>& size, T size_to_radius,
                  ffi::Buffer<ffi::S32>& table, ffi::Buffer<D>& upper,
                  ffi::Buffer<ffi::F64>& faces, double dz, bool stretched, Geometry<T>* g) {
  g->n = z.element_count();
  g->n_faces = faces.element_count();
  const int64_t cells = g->n_faces - 1;
  if (cells < 1 || size.element_count() != g->n || upper.element_count() != cells ||
      table.element_count() < 1) {
    return false;
  }
  g->z = z.typed_data();
  g->size = size.typed_data();
  g->size_to_radius = size_to_radius;
  g->upper = upper.typed_data();
  g->table = table.typed_data();
  g->faces = faces.typed_data();
  g->inv_dz = T(1.0 / dz);
  g->top = T(g->faces[cells]);
  g->table_last = int32_t(table.element_count() - 1);
  g->last_cell = int32_t(cells - 1);
  g->stretched = stretched;
  return true;
}

template <typename T, int F>
void GivenWeights(ffi::ThreadPool& pool, const Geometry<T>& g, const T* w, double length,
                  T* out) {
  const int64_t n = g.n;
  Fields<T, F>(pool, g, [w, n](int64_t lo, int64_t hi, double* chunk) {
    for (int field = 0; field < F; ++field) {
      for (int64_t i = lo; i < hi; ++i) chunk[field * kChunk + i - lo] = double(w[field * n + i]);
    }
  }, length, out);
}

// Σ_n w_n V_n,k / V_n / (L Δz_k) for each row of weights [F, N], F = 1 … 4 (grid_fields).
template <typename T, ffi::DataType D>
ffi::Error GridFields(ffi::ThreadPool pool, ffi::Buffer<D> z, ffi::Buffer<D> radius,
                      ffi::Buffer<D> weights, ffi::Buffer<ffi::S32> table, ffi::Buffer<D> upper,
                      ffi::Buffer<ffi::F64> faces, ffi::ResultBuffer<D> fields, double dz,
                      bool stretched, double length) {
  Geometry<T> g;
  if (!MakeGeometry<T, D>(z, radius, T(1), table, upper, faces, dz, stretched, &g)) {
    return ffi::Error::InvalidArgument("jaxsed_grid_fields: inconsistent shapes");
  }
  const int64_t cells = g.n_faces - 1, n_fields = fields->element_count() / cells;
  if (fields->element_count() != n_fields * cells || n_fields * g.n != weights.element_count()) {
    return ffi::Error::InvalidArgument("jaxsed_grid_fields: inconsistent shapes");
  }
  const T* w = weights.typed_data();
  T* out = fields->typed_data();
  switch (n_fields) {
    case 0: return ffi::Error::Success();
    case 1: GivenWeights<T, 1>(pool, g, w, length, out); break;
    case 2: GivenWeights<T, 2>(pool, g, w, length, out); break;
    case 3: GivenWeights<T, 3>(pool, g, w, length, out); break;
    case 4: GivenWeights<T, 4>(pool, g, w, length, out); break;
    default: return ffi::Error::InvalidArgument("jaxsed_grid_fields: at most 4 fields");
  }
  return ffi::Error::Success();
}

// (φ, β, drag) of the fluid update (coupling.update_fluid): the weights V_n, c_n and
// c_n (u(z_n) − v_x,n) with u interpolated linearly between the nodes and the drag factor
// c_n = (π/8) ρ_f d² (sqrt(C_∞ |u_r|) + sqrt(R_d ν/d))², |u_r| = sqrt(slip² + v_z² + ε²), in the
// order of operations of coupling._slip_and_drag and fluid_forces.cc.
template <typename T, ffi::DataType D>
ffi::Error DragFields(ffi::ThreadPool pool, ffi::Buffer<D> z, ffi::Buffer<D> vx,
                      ffi::Buffer<D> vz, ffi::Buffer<D> diameter, ffi::Buffer<D> volume,
                      ffi::Buffer<D> heights, ffi::Buffer<D> centres, ffi::Buffer<D> u_nodes,
                      ffi::Buffer<ffi::S32> table, ffi::Buffer<D> upper,
                      ffi::Buffer<ffi::F64> faces, ffi::Buffer<D> scalars,
                      ffi::ResultBuffer<D> fields, double dz, bool stretched, double length) {
  const int64_t n = z.element_count();
  Geometry<T> g;
  if (!MakeGeometry<T, D>(z, diameter, T(0.5), table, upper, faces, dz, stretched, &g)) {
    return ffi::Error::InvalidArgument("jaxsed_drag_fields: inconsistent shapes");
  }
  const int64_t cells = g.n_faces - 1;
  if (fields->element_count() != 3 * cells || vx.element_count() != n ||
      vz.element_count() != n || volume.element_count() != n ||
      heights.element_count() != cells + 2 || u_nodes.element_count() != cells + 2 ||
      centres.element_count() != cells || scalars.element_count() != 3) {
    return ffi::Error::InvalidArgument("jaxsed_drag_fields: inconsistent shapes");
  }
  const T* s = scalars.typed_data();
  const T nu = s[0], rho_f = s[1], eps2 = s[2];
  const T* zs = z.typed_data();
  const T* d = diameter.typed_data();
  const T* vxs = vx.typed_data();
  const T* vzs = vz.typed_data();
  const T* vol = volume.typed_data();
  const T* h = heights.typed_data();
  const T* cen = centres.typed_data();
  const T* un = u_nodes.typed_data();
  const T* __restrict__ zs_ = zs;
  auto weights = [=, &g](int64_t lo, int64_t hi, double* __restrict__ w) {
#pragma GCC ivdep
    for (int64_t i = lo; i < hi; ++i) {
      const T zn = zs_[i], dn = d[i], vzn = vzs[i];
      const int32_t cell = jaxsed::CellOf<T>(zn, g.inv_dz, g.table, g.table_last, g.upper,
                                             g.last_cell, g.stretched);
      const jaxsed::Slip<T> at = jaxsed::SlipAndDrag<T>(zn, vxs[i], vzn, dn, cell, cen, h, un,
                                                       nu, rho_f, eps2);
      w[i - lo] = double(vol[i]);
      w[kChunk + i - lo] = double(at.c);
      w[2 * kChunk + i - lo] = double(at.c * at.slip);
    }
  };
  Fields<T, 3>(pool, g, weights, length, fields->typed_data());
  return ffi::Error::Success();
}

}  // namespace

#define JAXSED_BIND_FIELDS(D)                                                                 \
  ffi::Ffi::Bind()                                                                           \
      .Ctx<ffi::ThreadPool>()                                                                \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<ffi::F64>>()       \
      .Ret<ffi::Buffer<D>>()                                                                 \
      .Attr<double>("dz").Attr<bool>("stretched").Attr<double>("length")

#define JAXSED_BIND_DRAG_FIELDS(D)                                                            \
  ffi::Ffi::Bind()                                                                           \
      .Ctx<ffi::ThreadPool>()                                                                \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                                           \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<ffi::F64>>()       \
      .Arg<ffi::Buffer<D>>()                                                                 \
      .Ret<ffi::Buffer<D>>()                                                                 \
      .Attr<double>("dz").Attr<bool>("stretched").Attr<double>("length")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedGridFieldsF32, (GridFields<float, ffi::F32>),
                              JAXSED_BIND_FIELDS(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedGridFieldsF64, (GridFields<double, ffi::F64>),
                              JAXSED_BIND_FIELDS(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedDragFieldsF32, (DragFields<float, ffi::F32>),
                              JAXSED_BIND_DRAG_FIELDS(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedDragFieldsF64, (DragFields<double, ffi::F64>),
                              JAXSED_BIND_DRAG_FIELDS(ffi::F64));
