// Front-to-back ordering of the sorted rasterizers' primitives (2DGS stage A, 3DGS stage B and
// the 3dgs baseline): one radix sort, shared, instead of a comparison sort in each.
#pragma once
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

namespace dpges {

// Stable sort of `order` (ascending primitive indices) by depth, front to back: the order of a
// stable comparison sort with d[a] < d[b] (ties in index order), by an LSD radix sort on the
// depths' bits mapped to unsigned integers in the same order (negative floats: all bits flipped;
// others: the sign bit set; -0 is made +0 first, as the comparison does not tell them apart).
// Depths must not be NaN (the callers sort valid primitives, whose depth is > near).  Why: the
// comparison sort's key loads d[a] jump all over memory; with this sort stage A's whole binning
// of lego's 25k splats went from 3.1 to 1.1 ms (benchmarks/README.md, session 12).
template <typename T, typename I>
void sort_by_depth(std::vector<I>& order, const T* d) {
  static_assert(std::is_floating_point_v<T> && (sizeof(T) == 4 || sizeof(T) == 8), "float or double depths");
  using K = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
  constexpr int kBits = 8 * int(sizeof(K));
  const size_t n = order.size();
  if (n < 2) return;
  std::vector<K> key(n), key_tmp(n);
  std::vector<I> idx_tmp(n);
  for (size_t i = 0; i < n; ++i) {
    const T v = d[order[i]] + T(0);  // -0 + 0 = +0
    K b;
    std::memcpy(&b, &v, sizeof(K));
    key[i] = (b >> (kBits - 1)) ? ~b : (b | (K(1) << (kBits - 1)));
  }
  for (int shift = 0; shift < kBits; shift += 8) {
    size_t count[257] = {0};
    for (size_t i = 0; i < n; ++i) ++count[((key[i] >> shift) & 0xFF) + 1];
    if (count[((key[0] >> shift) & 0xFF) + 1] == n) continue;  // every key has this digit: order stays
    for (int b = 0; b < 256; ++b) count[b + 1] += count[b];
    for (size_t i = 0; i < n; ++i) {
      const size_t pos = count[(key[i] >> shift) & 0xFF]++;
      key_tmp[pos] = key[i];
      idx_tmp[pos] = order[i];
    }
    key.swap(key_tmp);
    order.swap(idx_tmp);
  }
}

}  // namespace dpges
