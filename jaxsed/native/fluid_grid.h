// The fluid grid's cell look-up and the frozen fluid at a grain, shared by the kernels that
// read or fill the fluid column.
#ifndef JAXSED_NATIVE_FLUID_GRID_H_
#define JAXSED_NATIVE_FLUID_GRID_H_

#include <cmath>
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

// The frozen fluid at a grain of height zn in `cell` (coupling._slip_and_drag): the lower
// interpolation node (wall, cell centres, top face) and the weight of the next one, the slip
// u_x(zn) − v_x and the drag factor c = (π/8) ρ_f d² (sqrt(C_∞ |u_r|) + sqrt(R_d ν/d))² with
// |u_r| = sqrt(slip² + v_z² + ε²), in the XLA formulation's order of operations.
template <typename T>
struct Slip {
  int32_t lower;
  T weight, slip, c;
};

template <typename T>
inline Slip<T> SlipAndDrag(T zn, T vx, T vz, T d, int32_t cell, const T* __restrict__ centres,
                           const T* __restrict__ heights, const T* __restrict__ u_nodes, T nu,
                           T rho_f, T eps2) {
  Slip<T> s;
  s.lower = cell + (zn >= centres[cell] ? 1 : 0);
  const T h0 = heights[s.lower];
  s.weight = (zn - h0) / (heights[s.lower + 1] - h0);
  const T u0 = u_nodes[s.lower];
  s.slip = (u0 + s.weight * (u_nodes[s.lower + 1] - u0)) - vx;
  const T speed = std::sqrt(s.slip * s.slip + vz * vz + eps2);
  const T root = std::sqrt(T(0.5) * speed) + std::sqrt(T(24.0) * nu / d);
  s.c = T(M_PI / 8.0) * rho_f * (d * d) * (root * root);
  return s;
}

}  // namespace jaxsed

#endif  // JAXSED_NATIVE_FLUID_GRID_H_
