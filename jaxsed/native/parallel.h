// Blocks of a loop shared by the calling thread and XLA's intra-op thread pool.
#ifndef JAXSED_NATIVE_PARALLEL_H_
#define JAXSED_NATIVE_PARALLEL_H_

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>
#include <utility>

#include "xla/ffi/api/ffi.h"

namespace jaxsed {

// Runs body(lo, hi) over the blocks [b·block, min(n, (b + 1)·block)) and returns the sum of
// what it returns. Every thread takes blocks from one atomic counter, so the caller never waits
// for a task that has not started (no deadlock when the pool is busy): it waits only for blocks
// in progress. A task that starts after the call has returned finds no block left and touches
// nothing but the shared counters.
template <typename Body>
int64_t ParallelBlocks(xla::ffi::ThreadPool& pool, int64_t n, int64_t block, Body body) {
  struct Work {
    std::atomic<int64_t> next{0}, done{0}, total{0};
    int64_t blocks = 0;
  };
  auto work = std::make_shared<Work>();
  work->blocks = (n + block - 1) / block;
  auto drain = [work, n, block, body] {
    for (int64_t b = work->next.fetch_add(1); b < work->blocks; b = work->next.fetch_add(1)) {
      work->total.fetch_add(body(b * block, std::min(n, (b + 1) * block)));
      work->done.fetch_add(1, std::memory_order_release);
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->blocks) - 1;
  for (int64_t h = 0; h < helpers; ++h) {
    auto task = drain;  // Schedule takes the task by value (an rvalue)
    pool.Schedule(std::move(task));
  }
  drain();
  while (work->done.load(std::memory_order_acquire) < work->blocks) std::this_thread::yield();
  return work->total.load();
}

}  // namespace jaxsed

#endif  // JAXSED_NATIVE_PARALLEL_H_
