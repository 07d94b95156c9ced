// Shared by every C++ kernel library (pipeline/native builds them; this folder is on the
// include path).
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

namespace ibr {

// Run fn(k, thread) for k = 0 .. n - 1, handed out one at a time to n_threads threads
// (the caller's thread is thread 0): dynamic scheduling, so uneven items balance.
template <typename Fn>
void parallel_for(int64_t n, int n_threads, Fn fn) {
    std::atomic<int64_t> next{0};
    auto work = [&](int thread) {
        for (;;) {
            int64_t k = next.fetch_add(1, std::memory_order_relaxed);
            if (k >= n) break;
            fn(k, thread);
        }
    };
    n_threads = std::max(1, n_threads);
    std::vector<std::thread> pool;
    for (int i = 1; i < n_threads; ++i) pool.emplace_back(work, i);
    work(0);
    for (auto& t : pool) t.join();
}

}  // namespace ibr
