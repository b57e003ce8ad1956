// A work-sharing loop over XLA's CPU thread pool, shared by the native kernels.
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <utility>

#include "xla/ffi/api/ffi.h"

namespace nmpc_native {

// body(i) for i in [0, count): the calling thread and up to (pool threads - 1) tasks on XLA's
// CPU thread pool take indices from one counter until none is left, then the caller waits for
// the indices already taken.  It never waits for a task that has not started (the pool may be
// busy, of size 1, or run tasks inline), so it cannot deadlock; a task that starts late finds no
// index and ends, touching only the shared counters it co-owns.
template <typename F>
inline void parallel_for(xla::ffi::ThreadPool& pool, int64_t count, F&& body) {
  struct Shared {
    std::atomic<int64_t> next{0}, done{0};
    std::mutex m;
    std::condition_variable cv;
  };
  const int64_t tasks = std::min<int64_t>(pool.num_threads(), count) - 1;
  if (tasks <= 0) {
    for (int64_t i = 0; i < count; ++i) body(i);
    return;
  }
  auto shared = std::make_shared<Shared>();
  auto* fn = &body;  // valid while an index is being worked on: the caller waits for those
  auto work = [shared, fn, count]() {
    for (int64_t i; (i = shared->next.fetch_add(1)) < count;) {
      (*fn)(i);
      if (shared->done.fetch_add(1) + 1 == count) {
        std::lock_guard<std::mutex> lock(shared->m);
        shared->cv.notify_all();
      }
    }
  };
  for (int64_t t = 0; t < tasks; ++t) {
    auto task = work;
    pool.Schedule(std::move(task));
  }
  work();
  std::unique_lock<std::mutex> lock(shared->m);
  shared->cv.wait(lock, [&] { return shared->done.load() == count; });
}

}  // namespace nmpc_native
