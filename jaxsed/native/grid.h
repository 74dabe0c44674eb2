// The fluid grid's cell look-up, shared by the kernels that read or fill the fluid column.
#ifndef JAXSED_NATIVE_GRID_H_
#define JAXSED_NATIVE_GRID_H_

#include <cstdint>

namespace jaxsed {

// FluidGrid.cell_of: the cell holding y, by the table at resolution dz and one face comparison
// above the uniform part (`stretched`), clipped to the grid; a NaN height gives cell 0. y/dz as
// y·(1/dz): at a face either cell may come out, harmless for the continuous interpolants.
template <typename U>
inline int32_t CellOf(U y, U inv_dz, const int32_t* __restrict__ table, int32_t table_last,
                      const U* __restrict__ upper, int32_t last_cell, bool stretched) {
  // floor by truncation after clipping to [0, last] (also NaN → 0): it vectorises, floor not
  U fine = y * inv_dz;
  fine = fine >= U(0) ? fine : U(0);
  const U last = U(stretched ? table_last : last_cell);
  const int32_t m = int32_t(fine < last ? fine : last);
  if (!stretched) return m;
  const int32_t k = table[m];
  const int32_t up = k + (y >= upper[k] ? 1 : 0);
  return up < last_cell ? up : last_cell;
}

}  // namespace jaxsed

#endif  // JAXSED_NATIVE_GRID_H_
