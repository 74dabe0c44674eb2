// The Verlet neighbour table of jaxsed.neighbors.rebuild as an XLA FFI custom call for the CPU:
// the table of pairs closer than R_i + R_j + h_i + h_j (h: each grain's margin, half its skin)
// and the springs carried from the old table.
//
// Same table, slot for slot, as the XLA formulation (neighbors.build_table and
// _remap_history; their docstrings give the construction): grains sorted by the key
// (column, z-cell) with ties in index order (a stable sort, here by column first: a counting
// sort, then each column's few grains); the candidates of grain i are the
// first `window` grains of each of the three column windows (columns c − 1, c, c + 1, z-cells
// cz − 1 … cz + 1) in that order; a candidate is kept when |r_ij|² < (R_i + R_j + h_i + h_j)²
// and not both are glued, and the kept ones fill the slots in order. XLA builds [N, 3·window]
// candidate arrays, a cumulative sum and a scatter (≈ 20 ms for 15 000 grains); here one
// sort and one pass over the grains, split over XLA's threads.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kKeySpace = 2147483647;  // neighbors._KEY_SPACE
constexpr int64_t kBlock = 2048;
constexpr int64_t kChunk = 32;  // candidates tested together

template <typename T, ffi::DataType D>
ffi::Error NeighborTable(ffi::ThreadPool pool, ffi::Buffer<ffi::S32> cell_buffer,
                         ffi::Buffer<D> x_local_buffer, ffi::Buffer<D> z_buffer,
                         ffi::Buffer<D> diameter_buffer, ffi::Buffer<ffi::PRED> fixed_buffer,
                         ffi::Buffer<D> margin_buffer,
                         ffi::Buffer<ffi::S32> old_nbr_buffer, ffi::Buffer<D> old_xi_buffer,
                         ffi::ResultBuffer<ffi::S32> nbr_out, ffi::ResultBuffer<D> xi_out,
                         ffi::ResultBuffer<ffi::S32> largest_window_out,
                         ffi::ResultBuffer<ffi::S32> largest_count_out, double cell_height,
                         double cell_width, int64_t window, int64_t n_cells) {
  const int64_t n = int64_t(z_buffer.element_count());
  const int64_t capacity = n ? nbr_out->element_count() / n : 0;
  if (cell_buffer.element_count() != n || x_local_buffer.element_count() != n ||
      diameter_buffer.element_count() != n || fixed_buffer.element_count() != n ||
      margin_buffer.element_count() != n ||
      capacity * n != nbr_out->element_count() || xi_out->element_count() != capacity * n ||
      old_nbr_buffer.element_count() % (n ? n : 1) != 0 ||
      old_xi_buffer.element_count() != old_nbr_buffer.element_count() || n_cells < 3 ||
      window < 1) {
    return ffi::Error::InvalidArgument("jaxsed_neighbor_table: inconsistent shapes");
  }
  const int32_t* cell = cell_buffer.typed_data();
  const T* x_local = x_local_buffer.typed_data();
  const T* z = z_buffer.typed_data();
  const T* diameter = diameter_buffer.typed_data();
  const bool* fixed = fixed_buffer.typed_data();
  const T* margin = margin_buffer.typed_data();
  const int32_t* old_nbr = old_nbr_buffer.typed_data();
  const T* old_xi = old_xi_buffer.typed_data();
  const int64_t old_capacity = n ? old_nbr_buffer.element_count() / n : 0;
  int32_t* nbr = nbr_out->typed_data();
  T* xi = xi_out->typed_data();
  *largest_window_out->typed_data() = 0;
  *largest_count_out->typed_data() = 0;
  if (n == 0) return ffi::Error::Success();

  // the order of the keys (column, z-cell), ties by index: a counting sort by column (stable),
  // then each column's few grains sorted by (z-cell, index)
  const int64_t nz = kKeySpace / n_cells;
  const T height = T(cell_height);
  std::vector<int32_t> cz(n), order(n), column_start(n_cells + 1, 0);
  for (int64_t i = 0; i < n; ++i) {
    T fine = std::floor(z[i] / height);
    fine = fine >= T(0) ? fine : T(0);  // also NaN → 0
    fine = fine < T(nz - 1) ? fine : T(nz - 1);
    cz[i] = int32_t(fine);
    if (cell[i] < 0 || cell[i] >= n_cells) {
      return ffi::Error::InvalidArgument("jaxsed_neighbor_table: a column index is off the grid");
    }
    ++column_start[cell[i] + 1];
  }
  for (int64_t col = 0; col < n_cells; ++col) column_start[col + 1] += column_start[col];
  {
    std::vector<int32_t> next(column_start.begin(), column_start.end() - 1);
    for (int64_t i = 0; i < n; ++i) order[next[cell[i]]++] = int32_t(i);
  }
  for (int64_t col = 0; col < n_cells; ++col) {
    auto first = order.begin() + column_start[col], last = order.begin() + column_start[col + 1];
    std::sort(first, last, [&cz](int32_t a, int32_t b) {
      return cz[a] < cz[b] || (cz[a] == cz[b] && a < b);
    });
  }
  // the candidates' data in sorted order, so that a window is read as contiguous memory
  std::vector<int32_t> sorted_cz(n), sorted_cell(n);
  std::vector<T> sorted_x(n), sorted_z(n), sorted_diameter(n), sorted_margin(n);
  std::vector<uint8_t> sorted_fixed(n);
  for (int64_t pos = 0; pos < n; ++pos) {
    const int32_t j = order[pos];
    sorted_cz[pos] = cz[j];
    sorted_cell[pos] = cell[j];
    sorted_x[pos] = x_local[j];
    sorted_z[pos] = z[j];
    sorted_diameter[pos] = diameter[j];
    sorted_margin[pos] = margin[j];
    sorted_fixed[pos] = fixed[j];
  }

  const int64_t blocks = (n + kBlock - 1) / kBlock;
  std::vector<int64_t> widest(blocks, 0), fullest(blocks, 0);
  const T w = T(cell_width);
  const int32_t nc = int32_t(n_cells), half = nc / 2;
  // Rows [lo, hi) of the sorted order: grain i = order[at]. Consecutive grains of one column
  // come in ascending z-cell, so each of the three windows (z-cells cz − 1 … cz + 1 of columns
  // c − 1, c, c + 1) only moves up: its bounds are searched once per column and block and then
  // advanced (the stop passes every z-cell ≤ cz + 1, so it never falls behind the start). A
  // grain's candidates and slots are those of the table's definition above.
  auto rows = [&](int64_t lo, int64_t hi) {
    int64_t largest_window = 0, largest_count = 0;
    int32_t column = -1;
    int64_t start[3] = {0, 0, 0}, stop[3] = {0, 0, 0}, end[3] = {0, 0, 0};
    for (int64_t at = lo; at < hi; ++at) {
      const int32_t i = order[at];
      const int32_t zc = cz[i];
      if (cell[i] != column) {  // a new column: its three windows searched
        column = cell[i];
        for (int32_t offset = -1; offset <= 1; ++offset) {
          int32_t col = column + offset;  // periodic in x
          col = col < 0 ? col + nc : (col >= nc ? col - nc : col);
          const auto first = sorted_cz.begin() + column_start[col];
          const auto last = sorted_cz.begin() + column_start[col + 1];
          start[offset + 1] = std::lower_bound(first, last, zc - 1) - sorted_cz.begin();
          stop[offset + 1] = std::upper_bound(first, last, zc + 1) - sorted_cz.begin();
          end[offset + 1] = column_start[col + 1];
        }
      } else {
        for (int64_t o = 0; o < 3; ++o) {
          while (start[o] < end[o] && sorted_cz[start[o]] < zc - 1) ++start[o];
          while (stop[o] < end[o] && sorted_cz[stop[o]] <= zc + 1) ++stop[o];
        }
      }
      const T xi_i = x_local[i], zi = z[i], di = diameter[i], mi = margin[i];
      const int32_t ci = cell[i];
      const bool fi = fixed[i];
      int64_t count = 0;
      for (int64_t o = 0; o < 3; ++o) {
        largest_window = std::max(largest_window, stop[o] - start[o]);
        const int64_t last = std::min(stop[o], start[o] + window);
        // the candidates tested kChunk at a time without branches (vectorised), then the kept
        // ones written in order
        for (int64_t base = start[o]; base < last; base += kChunk) {
          const int64_t m = std::min<int64_t>(kChunk, last - base);
          uint8_t keep[kChunk];
#pragma omp simd
          for (int64_t u = 0; u < m; ++u) {
            const int64_t pos = base + u;
            int32_t dc = sorted_cell[pos] - ci;  // minimum image (neighbors.branch)
            dc = dc >= nc - half ? dc - nc : dc;
            dc = dc < -half ? dc + nc : dc;
            const T dx = T(dc) * w + (sorted_x[pos] - xi_i);
            const T dz = sorted_z[pos] - zi;
            const T reach = T(0.5) * (di + sorted_diameter[pos]) + (mi + sorted_margin[pos]);
            keep[u] = uint8_t((dx * dx + dz * dz < reach * reach) & (pos != at) &
                              !(fi & (sorted_fixed[pos] != 0)));
          }
          for (int64_t u = 0; u < m; ++u) {
            if (!keep[u]) continue;
            if (count < capacity) {
              const int32_t j = order[base + u];
              // the spring of the pair in the old table (_remap_history: 0 for a new pair)
              T spring = T(0);
              for (int64_t k = 0; k < old_capacity; ++k) {
                spring += old_nbr[k * n + i] == j ? old_xi[k * n + i] : T(0);
              }
              nbr[count * n + i] = j;
              xi[count * n + i] = spring;
            }
            ++count;
          }
        }
      }
      for (int64_t k = std::min(count, capacity); k < capacity; ++k) {
        nbr[k * n + i] = int32_t(n);
        xi[k * n + i] = T(0);
      }
      largest_count = std::max(largest_count, count);
    }
    widest[lo / kBlock] = largest_window;
    fullest[lo / kBlock] = largest_count;
    return int64_t(0);
  };
  jaxsed::ParallelBlocks(pool, n, kBlock, rows);
  *largest_window_out->typed_data() = int32_t(*std::max_element(widest.begin(), widest.end()));
  *largest_count_out->typed_data() = int32_t(*std::max_element(fullest.begin(), fullest.end()));
  return ffi::Error::Success();
}

}  // namespace

#define JAXSED_BIND_TABLE(D)                                                                  \
  ffi::Ffi::Bind()                                                                           \
      .Ctx<ffi::ThreadPool>()                                                                \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<D>>()              \
      .Arg<ffi::Buffer<D>>().Arg<ffi::Buffer<ffi::PRED>>().Arg<ffi::Buffer<D>>()              \
      .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<D>>()                                    \
      .Ret<ffi::Buffer<ffi::S32>>().Ret<ffi::Buffer<D>>()                                    \
      .Ret<ffi::Buffer<ffi::S32>>().Ret<ffi::Buffer<ffi::S32>>()                             \
      .Attr<double>("cell_height").Attr<double>("cell_width")                                \
      .Attr<int64_t>("window").Attr<int64_t>("n_cells")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedNeighborTableF32, (NeighborTable<float, ffi::F32>),
                              JAXSED_BIND_TABLE(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsedNeighborTableF64, (NeighborTable<double, ffi::F64>),
                              JAXSED_BIND_TABLE(ffi::F64));
