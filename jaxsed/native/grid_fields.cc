// Particle → fluid-cell fields by exact sphere–slab overlap (jaxsed.fields.grid_fields) as an
// XLA FFI custom call for the CPU.
//
// Same construction and precision as the XLA formulation (MODEL.md 5.1; the Python docstring of
// jaxsed/fields.py gives the equations): the share of sphere n below height y is a cubic in y
// between its bottom and top, so Σ_n w_n C_n(f)/V_n at every face f is a cumulative sum of the
// cubics' coefficients, added at the first face above the sphere's bottom and removed (with w_n
// added) at the first face above its top; in float64 whatever the run's precision. XLA runs the
// 2 × 4 × F scatters per grain as scalar loops with [F·4, N] transposes around them (≈ 2 ms of a
// 15 000-grain fluid update); here they are one pass over the grains.
#include <cstdint>
#include <vector>

#include "grid.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename T, ffi::DataType D>
ffi::Error GridFields(ffi::Buffer<D> z, ffi::Buffer<D> radius, ffi::Buffer<D> weights,
                      ffi::Buffer<ffi::S32> table, ffi::Buffer<D> upper,
                      ffi::Buffer<ffi::F64> faces, ffi::ResultBuffer<D> fields, double dz,
                      bool stretched, double length) {
  const int64_t n = z.element_count(), n_faces = faces.element_count(), cells = n_faces - 1;
  const int64_t n_fields = cells > 0 ? fields->element_count() / cells : 0;
  if (cells < 1 || radius.element_count() != n || n_fields * n != weights.element_count() ||
      upper.element_count() != cells || fields->element_count() != n_fields * cells ||
      table.element_count() < 1) {
    return ffi::Error::InvalidArgument("jaxsed_grid_fields: inconsistent shapes");
  }
  const T* zs = z.typed_data();
  const T* rs = radius.typed_data();
  const T* w = weights.typed_data();
  const int32_t* tab = table.typed_data();
  const T* up = upper.typed_data();
  const double* f = faces.typed_data();
  const int32_t table_last = int32_t(table.element_count() - 1), last_cell = int32_t(cells - 1);
  const T inv_dz = T(1.0 / dz), top = T(f[cells]);
  // first face above y: 0 below the wall, n_faces (dropped) at or above the top face
  auto first_face_above = [&](T y) -> int64_t {
    if (y < T(0)) return 0;
    if (y >= top) return n_faces;
    return jaxsed::CellOf<T>(y, inv_dz, tab, table_last, up, last_cell, stretched) + 1;
  };
  // per face, contiguous: the F·4 cubic coefficients (field-major), then the F whole weights
  const int64_t stride = n_fields * 5;
  std::vector<double> sums(n_faces * stride, 0.0), terms(stride);
  for (int64_t i = 0; i < n; ++i) {
    const double zz = double(zs[i]), r = double(rs[i]);
    const double scale = 3.0 / (4.0 * (r * r * r));
    const double coefficient[4] = {
        scale * (zz * zz * zz / 3.0 - r * r * zz + 2.0 * (r * r * r) / 3.0),
        scale * (r * r - zz * zz), scale * zz, scale * (-1.0 / 3.0)};
    for (int64_t field = 0; field < n_fields; ++field) {
      const double wn = double(w[field * n + i]);
      for (int power = 0; power < 4; ++power) terms[field * 4 + power] = wn * coefficient[power];
      terms[n_fields * 4 + field] = wn;
    }
    const int64_t below = first_face_above(zs[i] - rs[i]);
    const int64_t above = first_face_above(zs[i] + rs[i]);
    if (below < n_faces) {
      double* row = sums.data() + below * stride;
      for (int64_t j = 0; j < n_fields * 4; ++j) row[j] += terms[j];
    }
    if (above < n_faces) {
      double* row = sums.data() + above * stride;
      for (int64_t j = 0; j < n_fields * 4; ++j) row[j] -= terms[j];
      for (int64_t j = n_fields * 4; j < stride; ++j) row[j] += terms[j];
    }
  }
  T* out = fields->typed_data();
  for (int64_t face = 1; face < n_faces; ++face) {  // cumulative sums over the faces
    for (int64_t j = 0; j < stride; ++j) sums[face * stride + j] += sums[(face - 1) * stride + j];
  }
  auto share = [&](int64_t field, int64_t face) {
    const double* row = sums.data() + face * stride;
    const double* c = row + field * 4;
    const double y = f[face];
    return ((c[0] + c[1] * y) + c[2] * (y * y)) + c[3] * (y * y * y) + row[n_fields * 4 + field];
  };
  for (int64_t field = 0; field < n_fields; ++field) {
    for (int64_t k = 0; k < cells; ++k) {
      const double width = f[k + 1] - f[k];
      out[field * cells + k] = T((share(field, k + 1) - share(field, k)) / (length * width));
    }
  }
  return ffi::Error::Success();
}

}  // namespace

#define JAXSED_BIND_FIELDS(D)                                                                 \
  ffi::Ffi::Bind()                                                                           \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()                     \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<ffi::F64>>()       \
      .Ret<ffi::Buffer<D>>()                                                                 \
      .Attr<double>("dz").Attr<bool>("stretched").Attr<double>("length")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedGridFieldsF32, (GridFields<float, ffi::F32>),
                              JAXSED_BIND_FIELDS(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedGridFieldsF64, (GridFields<double, ffi::F64>),
                              JAXSED_BIND_FIELDS(ffi::F64));
